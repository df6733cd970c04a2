fn main() -> anyhow::Result<()> {
    let cli = standalone::cli::Cli::parse_with_config()?;
    // Progress bars own the terminal; the services log only warnings unless RUST_LOG says.
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    tokio::runtime::Runtime::new()?.block_on(standalone::cli::run(cli))?;
    Ok(())
}
