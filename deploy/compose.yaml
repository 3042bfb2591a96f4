# Local deployment: `docker compose -f deploy/compose.yaml up --build`
# Set SA6D_API_KEY in the environment (or an .env file beside this one) to require a key.
services:
  sa6d:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: sa6d-server:latest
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
volumes:
  sa6d-data:
