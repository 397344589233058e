//! `agriloc` — one multi-call binary: the launcher/supervisor, and every pipeline role as a
//! subcommand. The supervisor spawns its own executable with a role subcommand, so one
//! `cargo run --release --bin agriloc -- demo` builds and runs the whole pipeline.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod bench;
mod layout;
mod logcmd;
mod replay;
mod sensors;
mod supervisor;

/// Counts heap allocations so hot loops can report allocations per step in their health.
#[global_allocator]
static ALLOCATOR: shm_types::alloc::CountingAllocator = shm_types::alloc::CountingAllocator;

use agriloc_producer_runtime::ProducerArgs;

#[derive(Debug, Parser)]
#[command(
    name = "agriloc",
    version,
    about = "Centimetre localization for a market-gardening robot"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    // ---- launcher ----
    /// Run the whole pipeline on simulated sensors (no file needed).
    Demo(supervisor::DemoArgs),
    /// Run a pipeline described in a file (which backend per sensor).
    Up(supervisor::UpArgs),
    /// Replace one running producer (e.g. `agriloc swap gnss replay file=run.ubx`) while the
    /// rest of the pipeline keeps running.
    Swap(supervisor::SwapArgs),
    /// Remove shared-memory resources left by crashed processes.
    Clean(supervisor::CleanArgs),

    // ---- roles (started by the launcher; usable alone) ----
    /// A sensor producer: `agriloc producer gnss backend=hw device=/dev/ttyACM0`.
    Producer {
        #[command(subcommand)]
        sensor: ProducerRole,
    },
    /// The fusion process.
    Fusion(agriloc_fusion_node::FusionArgs),
    /// Guidance: cross-track and heading error to the current crop row, read zero-copy.
    Guidance(agriloc_consumers::ConsumerArgs),
    /// Log every sample of every service to an MCAP file.
    Logger(agriloc_consumers::logger::LoggerArgs),
    /// Live status: per-service rate and age, latency percentiles, filter status.
    Status(agriloc_consumers::ConsumerArgs),

    // ---- tools ----
    /// GNSS receiver tools (decode, configure).
    Gnss {
        #[command(subcommand)]
        cmd: agriloc_gnss::cli::Command,
    },
    /// Magnetometer tools (calibrate, check, self-test).
    Mag {
        #[command(subcommand)]
        cmd: agriloc_hmc5883l::cli::Command,
    },
    /// Run the fusion core again on a logged run's inputs and compare every pose bit for bit.
    Replay(replay::ReplayArgs),
    /// A run's log (all its segments as one): info, cat, recover.
    Log {
        #[command(subcommand)]
        cmd: logcmd::LogCmd,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        cmd: bench::Command,
    },
    /// Byte layout of a shared-memory type and its service's QoS, for clients in other
    /// languages: JSON (default) or a generated Python ctypes module / C header.
    Layout(layout::LayoutArgs),
    /// One process of a `bench latency` baseline (started by the benchmark).
    #[command(hide = true)]
    BenchNode(bench::latency::NodeArgs),
}

#[derive(Debug, Subcommand)]
enum ProducerRole {
    /// u-blox NEO-M8P GNSS RTK receiver.
    Gnss(ProducerArgs),
    /// PX4Flow optical-flow camera.
    Flow(ProducerArgs),
    /// HMC5883L magnetometer.
    Mag(ProducerArgs),
    /// Hall-effect wheel odometer.
    Odom(ProducerArgs),
    /// Ground truth of a simulated run.
    Truth(ProducerArgs),
}

/// iceoryx2's default logger prints the `Debug` form of the object a message comes from: a
/// few kilobytes (a service builder with the whole configuration) per dead-node clean-up. Every
/// agriloc process logs iceoryx2's messages as one line each instead.
struct OneLineLog;

impl iceoryx2_log::Log for OneLineLog {
    fn log(
        &self,
        level: iceoryx2_log::LogLevel,
        _origin: core::fmt::Arguments,
        message: core::fmt::Arguments,
    ) {
        use iceoryx2_log::LogLevel as L;
        let tag = match level {
            L::Trace => "trace",
            L::Debug => "debug",
            L::Info => "info",
            L::Warn => "warning",
            L::Error => "error",
            L::Fatal => "fatal",
        };
        eprintln!("iceoryx2 {tag}: {message}");
    }
}

static ONE_LINE_LOG: OneLineLog = OneLineLog;

/// The role name whose tuning variables apply to this command, if it is a pipeline process.
fn tuned_role(c: &Command) -> Option<&'static str> {
    Some(match c {
        Command::Producer { sensor } => match sensor {
            ProducerRole::Gnss(_) => "gnss",
            ProducerRole::Flow(_) => "flow",
            ProducerRole::Mag(_) => "mag",
            ProducerRole::Odom(_) => "odom",
            ProducerRole::Truth(_) => "truth",
        },
        Command::Fusion(_) => "fusion",
        Command::Guidance(_) => "guidance",
        Command::Logger(_) => "logger",
        Command::Status(_) => "status",
        Command::BenchNode(n) => match n.kind.as_str() {
            "source" => "flow",
            "relay" => "fusion",
            _ => "guidance",
        },
        _ => return None,
    })
}

fn apply_tuning(role: &str) -> Result<(), shm_types::tuning::TuningError> {
    let t = shm_types::tuning::Tuning::from_env(role)?;
    if !t.is_empty() {
        t.apply()?;
        eprintln!("agriloc {role}: tuning applied: {}", t.describe());
    }
    Ok(())
}

fn main() -> ExitCode {
    // Before anything can log through iceoryx2 (the logger can be set only once).
    iceoryx2_log::set_logger(&ONE_LINE_LOG);
    let cli = Cli::parse();
    if matches!(
        cli.command,
        Command::Gnss { .. }
            | Command::Mag { .. }
            | Command::Replay(_)
            | Command::Log { .. }
            | Command::Bench { .. }
    ) {
        // The offline tools print to stdout for pipes (`agriloc bench accuracy --json | head`):
        // a closed pipe ends them quietly, as for any Unix filter, instead of a println! panic.
        // Pipeline roles keep SIGPIPE ignored (Rust's default) and handle EPIPE as an error.
        // SAFETY: called before any thread exists; restores the default disposition.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    // Real-time tuning a pipeline process was asked for (AGRILOC_CPU_<ROLE>, AGRILOC_RT_PRIO,
    // AGRILOC_MLOCKALL), applied before any thread exists; refused knobs stop it with the reason.
    if let Some(role) = tuned_role(&cli.command)
        && let Err(e) = apply_tuning(role)
    {
        eprintln!("agriloc {role}: {e}");
        return ExitCode::FAILURE;
    }
    let result = match cli.command {
        Command::Demo(a) => supervisor::demo(&a),
        Command::Up(a) => supervisor::up(&a),
        Command::Swap(a) => supervisor::swap(&a),
        Command::Clean(a) => supervisor::clean(&a),
        Command::Producer { sensor } => match sensor {
            ProducerRole::Gnss(a) => agriloc_gnss::run(&a),
            ProducerRole::Flow(a) => agriloc_px4flow::run(&a),
            ProducerRole::Mag(a) => agriloc_hmc5883l::run(&a),
            ProducerRole::Odom(a) => agriloc_odometer::run(&a),
            ProducerRole::Truth(a) => agriloc_producer_runtime::truth::run(&a),
        },
        Command::Fusion(a) => agriloc_fusion_node::run(&a),
        Command::Guidance(a) => agriloc_consumers::guidance::run(&a),
        Command::Logger(a) => agriloc_consumers::logger::run(&a),
        Command::Status(a) => agriloc_consumers::status::run(&a),
        Command::Gnss { cmd } => agriloc_gnss::cli::run(cmd),
        Command::Mag { cmd } => agriloc_hmc5883l::cli::run(cmd),
        Command::Replay(a) => replay::run(&a),
        Command::Log { cmd } => logcmd::run(&cmd),
        Command::Bench { cmd } => bench::run(cmd),
        Command::Layout(a) => layout::run(&a),
        Command::BenchNode(a) => bench::latency::node(&a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("agriloc: {e}");
            ExitCode::FAILURE
        }
    }
}
