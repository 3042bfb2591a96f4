//! Typed client of the sa6d service (gRPC and HTTP/JSON), shared by the `sa6d` CLI and the tests.
