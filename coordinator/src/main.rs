fn main() -> anyhow::Result<()> {
    let cli = coordinator::cli::Cli::parse_with_config()?;
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    tokio::runtime::Runtime::new()?.block_on(coordinator::cli::run(cli))?;
    Ok(())
}
