//! `sa6d-server`: the long-running gRPC + HTTP/JSON pose service.

fn main() -> anyhow::Result<()> {
    anyhow::bail!("sa6d-server: the service is not built yet (issue: the service)")
}
