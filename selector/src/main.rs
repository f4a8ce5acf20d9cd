//! `amf-selector`: tells a fine-tuning job which task to demonstrate next.
//!
//! Subcommands: `serve` (the long-lived iceoryx2 service), `rank` (the same engine on an `.npz`
//! file), `wire-layout` (the wire contract as JSON, for clients in other languages) and
//! `print-config` (the default configuration as TOML).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

use amf_selector::config::Config;
use amf_selector::{offline, serve};

/// Active Multi-task Fine-tuning task selector.
#[derive(Debug, Parser)]
#[command(name = "amf-selector", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve rank requests over iceoryx2 shared memory until SIGINT/SIGTERM.
    ///
    /// Prints `ready instance=NAME` on stdout once clients can connect. Logs go to stderr;
    /// set RUST_LOG (e.g. RUST_LOG=amf_selector=debug) for more.
    Serve {
        /// Instance name, [A-Za-z0-9_-]{1,64}; clients connect with the same name.
        #[arg(long)]
        instance: Option<String>,
        /// TOML configuration file (see `amf-selector print-config`).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Test hook (see `fault_injection.rs`): misbehave on purpose, e.g. `panic-on-seed=N`.
        #[arg(long, hide = true, value_name = "SPEC")]
        fault_injection: Option<String>,
    },
    /// Rank one request stored in an .npz file and write the answer as JSON.
    ///
    /// npz keys are the wire field names plus scalar parameters as 0-d arrays. `kind` (string:
    /// rank (default), pool or gp) picks the request. rank: conditioning, targets,
    /// target_weights, target_tasks, candidates, candidate_block, block_task, block_weight,
    /// task_counts. pool: pool_embeddings, pool_traj, traj_task, traj_loglik, task_weights,
    /// conditioning, task_counts. gp: pool_states, task_features, pool_traj, traj_task,
    /// traj_loglik, task_weights, conditioning_states, conditioning_tasks, task_counts.
    /// Scalars: objective (string), noise_var, prior_var, normalize, batch_size, seed,
    /// n_tasks, temperature, max_proxies, kernel (string: rbf or matern52),
    /// state_lengthscale, task_lengthscale.
    Rank {
        /// The request (.npz).
        #[arg(long)]
        input: PathBuf,
        /// Where to write the ranking (.json); `-` for stdout.
        #[arg(long)]
        output: PathBuf,
        /// TOML configuration file (limits, defaults, threads).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Print where the time went (reading the file, validation, compute, writing the
        /// answer, and the total since the process entered main) as one JSON line on stderr.
        #[arg(long)]
        timings: bool,
    },
    /// Print the wire layout (structs, offsets, codes, service names).
    WireLayout {
        /// Print JSON (the only format; the flag makes scripts explicit).
        #[arg(long)]
        json: bool,
    },
    /// Print the default configuration as TOML.
    PrintConfig,
}

fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

fn run(cli: Cli, entered: Instant) -> Result<(), Box<dyn std::error::Error>> {
    match cli.command {
        Command::Serve {
            instance,
            config,
            fault_injection,
        } => {
            init_logging();
            if let Some(spec) = fault_injection {
                let plan: amf_selector::fault_injection::FaultPlan = spec.parse()?;
                let _ = amf_selector::fault_injection::install(plan);
            }
            let mut config = Config::load(config.as_deref())?;
            if let Some(instance) = instance {
                config.service.instance = instance;
            }
            amf_bridge::service::validate_instance_name(&config.service.instance)?;
            serve::serve(&config)?;
        }
        Command::Rank {
            input,
            output,
            config,
            timings,
        } => {
            let config = Config::load(config.as_deref())?;
            let handler = config.handler();
            amf_bridge::decode::set_check_threads(config.engine.threads);
            amf_selector::engine::backend::init(&handler.engine.gpu).map_err(|e| {
                format!("engine.device = \"cuda\", but {e} (use device = \"auto\" to fall back to the CPU)")
            })?;
            let (outcome, phases) = offline::rank_file_timed(&input, &handler)?;
            let writing = Instant::now();
            if output.as_os_str() == "-" {
                println!("{}", serde_json::to_string_pretty(&outcome)?);
            } else {
                offline::write_json(&outcome, &output)?;
            }
            if timings {
                let line = serde_json::json!({
                    "read_us": phases.read_us,
                    "validate_us": phases.validate_us,
                    "compute_us": phases.compute_us,
                    "write_us": writing.elapsed().as_secs_f64() * 1e6,
                    "main_us": entered.elapsed().as_secs_f64() * 1e6,
                });
                eprintln!("{line}");
            }
        }
        Command::WireLayout { json: _ } => {
            println!(
                "{}",
                serde_json::to_string_pretty(&amf_bridge::layout::wire_layout())?
            );
        }
        Command::PrintConfig => print!("{}", Config::default().to_toml()),
    }
    Ok(())
}

/// What `--version` prints after the name: the crate's version (the workspace's, which the
/// Python wheel shares) and the wire protocol version, which clients must match.
fn version_text() -> &'static str {
    // Built once per process; clap keeps a `&'static str` (its owned strings need a feature).
    Box::leak(
        format!(
            "{} (wire protocol {})",
            env!("CARGO_PKG_VERSION"),
            amf_bridge::wire::PROTOCOL_VERSION
        )
        .into_boxed_str(),
    )
}

fn main() -> ExitCode {
    let entered = Instant::now();
    let matches = Cli::command().version(version_text()).get_matches();
    let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    match run(cli, entered) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("amf-selector: {e}");
            ExitCode::from(2)
        }
    }
}
