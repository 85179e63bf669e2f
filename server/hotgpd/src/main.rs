//! `hotgpd`: thin entry point. Flags and config in `config`, handlers in `service`, the
//! Zenoh loop in `server`.

use std::process::ExitCode;
use std::sync::Arc;

use anyhow::Context;
use clap::Parser;
use hotgpd::config::{Cli, Command, ServeArgs, Settings};
use hotgpd::ownership::{DataDirLock, Ownership};
use hotgpd::service::Service;
use tracing_subscriber::EnvFilter;

// Measured faster than the system allocator for the model's many small tensors (DESIGN.md).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn init_logging(filter: &str) -> anyhow::Result<()> {
    let filter = EnvFilter::try_new(filter).with_context(|| format!("bad --log filter {filter:?}"))?;
    // Logs go to stderr so stdout stays clean for the benchmark's JSON line.
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colour codes only on a terminal: test harnesses read the log as text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        None => serve(&cli.serve),
        Some(Command::Serve(args)) => serve(args.as_ref()),
        Some(Command::Health(args)) => init_logging("warn").and_then(|()| hotgpd::health::probe(args)),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("hotgpd: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn serve(args: &ServeArgs) -> anyhow::Result<()> {
    let settings = Settings::resolve(args)?;
    init_logging(&settings.log)?;
    let zenoh_config = settings.zenoh_config()?;
    let transport_max = hotgpd::config::zenoh_max_message_size(&zenoh_config);
    let limits = settings.limits.clone().within_transport(transport_max);
    let ownership = Ownership::new(&settings.own, &settings.key_prefix)?;
    if let Some(instance) = &settings.instance {
        hotgpd::health::check_instance(instance)?;
    }
    // One writer per data dir, held until the process ends (see `ownership`).
    let _lock = DataDirLock::acquire(&settings.data_dir)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("hotgpd")
        .build()?;
    let served = runtime.block_on(async {
        let data_dir = settings.data_dir.clone();
        let service_limits = limits.clone();
        // Opening reads the index of the stored models from disk: blocking work.
        let service = tokio::task::spawn_blocking(move || Service::open(&data_dir, service_limits)).await??;
        let service = Arc::new(service);
        let listen = zenoh_config.get_json("listen/endpoints").unwrap_or_default();
        let mode = zenoh_config.get_json("mode").unwrap_or_default();
        let session = zenoh::open(zenoh_config)
            .await
            .map_err(|e| anyhow::anyhow!("opening the zenoh session: {e}"))?;
        tracing::info!(
            listen = %listen,
            mode = %mode,
            data_dir = %settings.data_dir.display(),
            database = %service.store().path().display(),
            models = service.model_names().len(),
            max_batch = limits.max_batch,
            max_request_bytes = limits.max_request_bytes,
            max_reply_bytes = limits.max_reply_bytes,
            zenoh_max_message_size = transport_max,
            idle_unload_secs = settings.idle_unload_secs,
            "hotgpd started"
        );
        hotgpd::server::run_owned(
            session,
            Arc::clone(&service),
            ownership,
            settings.instance.clone(),
            std::time::Duration::from_secs(settings.idle_unload_secs),
            shutdown_signal(),
        )
        .await?;
        let svc = Arc::clone(&service);
        tokio::task::spawn_blocking(move || svc.persist_all_last_used()).await?;
        drop(service);
        tracing::info!("stopped");
        anyhow::Ok(())
    });
    // Handlers have been drained by `run`; do not wait on anything left behind.
    runtime.shutdown_timeout(std::time::Duration::from_secs(5));
    served
}

/// Resolves on SIGINT or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!("cannot listen for SIGINT: {e}");
            std::future::pending::<()>().await;
        }
    };
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!("cannot listen for SIGTERM: {e}");
                std::future::pending::<()>().await;
            }
        }
    };
    tokio::select! {
        _ = ctrl_c => tracing::info!("SIGINT"),
        _ = term => tracing::info!("SIGTERM"),
    }
}
