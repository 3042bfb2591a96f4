# Local deployment, two ways (pick one with --profile; both publish 50051 and 8080 on loopback):
#   replicas: PostgreSQL + two stateless sa6d replicas + nginx in front
#     docker compose -f deploy/compose.yaml --profile replicas up --build
#   single:   one sa6d over its own file store (a named volume), no database
#     docker compose -f deploy/compose.yaml --profile single up --build
# Set SA6D_API_KEY in the environment (or an .env file beside this one) to require a key, and
# SA6D_PG_PASSWORD for the database password (a local default otherwise).
x-sa6d-image: &sa6d-image
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: sa6d-server:latest

# One replica of the replicated set: catalogue in PostgreSQL, nothing of its own to keep.
x-sa6d-replica: &sa6d-replica
  <<: *sa6d-image
  profiles: [replicas]
  environment:
    SA6D_API_KEY: ${SA6D_API_KEY:-}
    SA6D_STORE: postgres://sa6d:${SA6D_PG_PASSWORD:-sa6d-local}@postgres:5432/sa6d
    SA6D_MODEL_CACHE_MB: "2048"
    SA6D_MAX_CONCURRENT_ESTIMATES: "2"
    SA6D_INFERENCE_THREADS: "2"
  depends_on:
    postgres: {condition: service_healthy}
  # The image's health check polls /ready, which includes the database.
  stop_grace_period: 40s
  deploy:
    resources:
      limits:
        cpus: "2"
        memory: 4g
  restart: unless-stopped

services:
  sa6d:
    <<: *sa6d-image
    profiles: [single]
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:8080:8080"
    environment:
      SA6D_API_KEY: ${SA6D_API_KEY:-}
      SA6D_MAX_CONCURRENT_ESTIMATES: "2"
      SA6D_INFERENCE_THREADS: "2"
    volumes:
      - sa6d-data:/var/lib/sa6d
    stop_grace_period: 40s
    deploy:
      resources:
        limits:
          cpus: "2"
          memory: 8g
    restart: unless-stopped

  postgres:
    image: postgres:15
    profiles: [replicas]
    environment:
      POSTGRES_USER: sa6d
      POSTGRES_DB: sa6d
      POSTGRES_PASSWORD: ${SA6D_PG_PASSWORD:-sa6d-local}
    volumes:
      - sa6d-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U sa6d -d sa6d -h 127.0.0.1"]
      interval: 2s
      timeout: 2s
      retries: 30
    restart: unless-stopped

  sa6d-1:
    <<: *sa6d-replica
  sa6d-2:
    <<: *sa6d-replica

  # gRPC over HTTP/2 (grpc_pass) on 50051 and HTTP/JSON on 8080, spread over both replicas.
  lb:
    image: nginx:1.27
    profiles: [replicas]
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:8080:8080"
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    depends_on:
      sa6d-1: {condition: service_healthy}
      sa6d-2: {condition: service_healthy}
    restart: unless-stopped

volumes:
  sa6d-data:
  sa6d-pg:
