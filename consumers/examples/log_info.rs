//! Prints what an agriloc MCAP log holds: run metadata, and per service the records, the
//! sequence gaps (recounted from the sample headers in the file) and the rate.
//!
//! `cargo run -p agriloc-consumers --example log_info -- FILE.mcap`

fn main() -> std::process::ExitCode {
    let Some(path) = std::env::args().nth(1) else {
        eprintln!("usage: log_info FILE.mcap");
        return std::process::ExitCode::FAILURE;
    };
    match agriloc_consumers::logfile::read_log_recover(&path) {
        Ok((log, damage)) => {
            print!("{}", log.describe());
            if let Some(d) = damage {
                eprintln!("{path}: not closed cleanly, read up to the damage: {d}");
            }
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("{e}");
            std::process::ExitCode::FAILURE
        }
    }
}
