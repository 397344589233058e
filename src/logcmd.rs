//! `agriloc log info|cat|recover`: a run's log as one, across the segments its logger
//! generations wrote (`run.mcap`, `run.1.mcap`, …).

use std::path::PathBuf;

use agriloc_consumers::logfile::{
    LoggedSample, create_segment, header_of, read_log_recover, read_run, write_recovered,
};

#[derive(Debug, Clone, clap::Subcommand)]
pub enum LogCmd {
    /// Segments (finished or left by a killed logger, duplicates removed), run metadata, and
    /// per service records, gaps, publishers and rate of the merged run.
    Info {
        /// Any segment of the run.
        log: PathBuf,
    },
    /// One line per record of the merged run: log time, service, publisher pid, seq,
    /// measurement time (and x, y, flags for poses).
    Cat {
        log: PathBuf,
        /// Only this service (e.g. fusion/pose, sensor/gnss).
        #[arg(long)]
        service: Option<String>,
    },
    /// Writes a finished copy of one segment (every closed chunk of a file a killed logger left
    /// without footer), readable by `mcap info`; the original is not touched, and `--out` is
    /// never overwritten (an existing name gets the next free segment number).
    Recover {
        segment: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
}

pub fn run(cmd: &LogCmd) -> Result<(), String> {
    use std::io::Write;
    match cmd {
        LogCmd::Info { log } => {
            print!("{}", read_run(log)?.describe());
            Ok(())
        }
        LogCmd::Cat { log, service } => {
            let run = read_run(log)?;
            let stdout = std::io::stdout();
            let mut w = std::io::BufWriter::new(stdout.lock());
            for r in &run.log.records {
                if service.as_deref().is_some_and(|s| s != &*r.service) {
                    continue;
                }
                let Some(h) = header_of(&r.bytes) else {
                    continue;
                };
                let extra = match r.typed() {
                    Some(LoggedSample::Pose(p)) => {
                        format!(
                            " x={:.4} y={:.4} flags={:#x} sigma_xy={:.4} cov_xy={:e},{:e},{:e}",
                            p.x_m,
                            p.y_m,
                            p.status.flags,
                            p.sigma_xy_m(),
                            p.cov[0],
                            p.cov[1],
                            p.cov[6]
                        )
                    }
                    Some(LoggedSample::Truth(t)) => format!(" x={:.4} y={:.4}", t.x_m, t.y_m),
                    _ => String::new(),
                };
                let line = writeln!(
                    w,
                    "{} {} pid={} seq={} t_meas={}{extra}",
                    r.log_time_ns, r.service, h.producer_pid, h.seq, h.t_meas_ns
                );
                if line.is_err() {
                    return Ok(()); // a closed pipe (`| head`) ends quietly
                }
            }
            let _ = w.flush();
            Ok(())
        }
        LogCmd::Recover { segment, out } => {
            let (log, damage) = read_log_recover(segment)?;
            let seg = create_segment(out).map_err(|e| e.to_string())?;
            let file = write_recovered(
                &log,
                std::io::BufWriter::new(seg.file),
                &segment.display().to_string(),
                damage.as_deref(),
            )
            .map_err(|e| format!("{}: {e}", seg.path.display()))?;
            file.into_inner()
                .map_err(|e| format!("{}: {}", seg.path.display(), e.error()))?
                .sync_all()
                .map_err(|e| format!("{}: {e}", seg.path.display()))?;
            println!(
                "{}: {} records recovered from {} ({})",
                seg.path.display(),
                log.records.len(),
                segment.display(),
                damage.as_deref().unwrap_or("the file was complete")
            );
            Ok(())
        }
    }
}
