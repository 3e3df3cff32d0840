//! `fleetmap-fault-node`: the processes the fault-injection suite kills, stops and runs in
//! network namespaces — a server, an agent, a TCP relay.
//!
//! `server` and `agent` call the same library entry points as `fleetmap-server run` and
//! `fleetmap-agent run` (`Server::start` with a store; `fleetmap_agent::shell::run`, with
//! `--state-dir`), so a `kill -9` of one of these is a `kill -9` of the real thing. They live
//! here rather than being found as the real binaries because cargo only tells an integration
//! test where the binaries of *its own* package are (`CARGO_BIN_EXE_*`): this one is always
//! built, fresh, with the suite, whatever `-p` selection ran it; a path guessed under
//! `target/` could be stale or missing.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "fleetmap-fault-node")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// A server with a durable store; prints `http <addr>` once it serves.
    Server {
        /// Zenoh endpoint of the router.
        #[arg(long)]
        zenoh: String,
        /// HTTP listen address.
        #[arg(long, default_value = "127.0.0.1:0")]
        http: String,
        /// The store's file.
        #[arg(long)]
        store: PathBuf,
    },
    /// `fleetmap-agent run`.
    Agent(Box<fleetmap_agent::shell::RunArgs>),
    /// A pass-through TCP relay ([`fleetmap_tests::chaos::ChaosProxy`]); prints `listening <addr>`.
    Relay {
        /// Listen address.
        #[arg(long)]
        listen: SocketAddr,
        /// Where to forward.
        #[arg(long)]
        upstream: SocketAddr,
    },
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn"));
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    runtime.block_on(async {
        match cli.command {
            Command::Server { zenoh, http, store } => {
                let config = fleetmap_server::ServerConfig {
                    zenoh: vec![zenoh],
                    http,
                    store: Some(store),
                    ..fleetmap_server::ServerConfig::default()
                };
                let server = fleetmap_server::Server::start(&config).await?;
                println!("http {}", server.http_addr());
                // Runs until killed: the suite ends it with SIGKILL, as a crash would.
                std::future::pending::<()>().await;
                Ok(())
            }
            Command::Agent(args) => fleetmap_agent::shell::run(*args).await,
            Command::Relay { listen, upstream } => {
                let proxy = fleetmap_tests::chaos::ChaosProxy::start(listen, upstream, 0)
                    .await
                    .with_context(|| format!("relay on {listen}"))?;
                println!("listening {}", proxy.addr());
                std::future::pending::<()>().await;
                Ok(())
            }
        }
    })
}
