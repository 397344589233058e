//! Real-time tuning knobs of a pipeline process: CPU affinity, SCHED_FIFO priority and
//! `mlockall`, read from the environment (so a supervisor hands them to every child unchanged)
//! and applied once at start-up, before any thread exists (threads inherit all three).
//!
//! | variable | effect |
//! |---|---|
//! | `AGRILOC_CPU_<ROLE>=2` or `=0,1` (`<ROLE>` = `FLOW`, `FUSION`, `GUIDANCE`, …), else `AGRILOC_CPU` | `sched_setaffinity` to those CPUs |
//! | `AGRILOC_RT_PRIO_<ROLE>=50`, else `AGRILOC_RT_PRIO` | `SCHED_FIFO` at that priority (1..=99) |
//! | `AGRILOC_MLOCKALL=1` | `mlockall(MCL_CURRENT \| MCL_FUTURE)`: no page faults later |
//!
//! A knob that was asked for and cannot be applied is an error naming why and how to allow it:
//! a process never runs silently without the tuning its operator requested.
//!
//! Also here: the process's own CPU time and peak RSS ([`rusage_self`]), which every health
//! report carries so that a benchmark can read them per process.

use core::fmt;

pub const CPU_ENV: &str = "AGRILOC_CPU";
pub const RT_PRIO_ENV: &str = "AGRILOC_RT_PRIO";
pub const MLOCKALL_ENV: &str = "AGRILOC_MLOCKALL";

/// What one process was asked to apply.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Tuning {
    pub cpus: Option<Vec<usize>>,
    pub fifo_priority: Option<i32>,
    pub mlockall: bool,
}

/// A knob that was asked for but is malformed or refused by the kernel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TuningError {
    /// The variable's value does not parse.
    Malformed {
        var: String,
        value: String,
        expected: &'static str,
    },
    /// A CPU the machine does not have (or that this process may not use).
    Affinity { cpus: Vec<usize>, errno: i32 },
    /// SCHED_FIFO refused: `errno` EPERM means no CAP_SYS_NICE and RLIMIT_RTPRIO too low.
    Fifo {
        priority: i32,
        errno: i32,
        rlimit_rtprio: u64,
    },
    /// mlockall refused (EPERM: no CAP_IPC_LOCK; ENOMEM: RLIMIT_MEMLOCK too low).
    Mlockall { errno: i32, rlimit_memlock: u64 },
}

fn errno_name(e: i32) -> &'static str {
    match e {
        libc::EPERM => "EPERM",
        libc::EINVAL => "EINVAL",
        libc::ENOMEM => "ENOMEM",
        libc::EAGAIN => "EAGAIN",
        libc::ESRCH => "ESRCH",
        _ => "error",
    }
}

impl fmt::Display for TuningError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Malformed {
                var,
                value,
                expected,
            } => write!(f, "{var}={value:?}: expected {expected}"),
            Self::Affinity { cpus, errno } => write!(
                f,
                "CPU affinity {cpus:?} refused ({} {errno}): this machine has CPUs 0..{} \
                 (or a cgroup cpuset excludes them)",
                errno_name(*errno),
                online_cpus().saturating_sub(1)
            ),
            Self::Fifo {
                priority,
                errno,
                rlimit_rtprio,
            } => {
                write!(
                    f,
                    "SCHED_FIFO priority {priority} not permitted ({} {errno}; RLIMIT_RTPRIO is \
                     {rlimit_rtprio}): run as root with CAP_SYS_NICE (in a container: \
                     --cap-add SYS_NICE), `setcap cap_sys_nice+ep` the binary, or raise rtprio \
                     (`ulimit -r {priority}`, limits.conf `rtprio`)",
                    errno_name(*errno)
                )?;
                if *errno == libc::EPERM && *rlimit_rtprio >= *priority as u64 {
                    // Allowed by the limit yet refused: a cgroup without an RT budget.
                    write!(
                        f,
                        "; the limit allows it, so the cgroup has no real-time budget \
                         (cpu.rt_runtime_us = 0, or cgroup v2 without RT group scheduling)"
                    )?;
                }
                Ok(())
            }
            Self::Mlockall {
                errno,
                rlimit_memlock,
            } => write!(
                f,
                "mlockall refused ({} {errno}; RLIMIT_MEMLOCK is {rlimit_memlock} bytes): needs \
                 CAP_IPC_LOCK or a higher memlock limit (`ulimit -l unlimited`)",
                errno_name(*errno)
            ),
        }
    }
}

impl std::error::Error for TuningError {}

fn last_errno() -> i32 {
    std::io::Error::last_os_error().raw_os_error().unwrap_or(0)
}

/// Number of CPUs online.
pub fn online_cpus() -> usize {
    // SAFETY: sysconf has no preconditions.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    if n > 0 { n as usize } else { 1 }
}

/// Parses `2` or `0,1` or `0-3`.
pub fn parse_cpus(var: &str, value: &str) -> Result<Vec<usize>, TuningError> {
    let bad = || TuningError::Malformed {
        var: var.to_owned(),
        value: value.to_owned(),
        expected: "CPU numbers such as 1, 0,1 or 0-3",
    };
    let mut cpus = Vec::new();
    for part in value.split(',').map(str::trim) {
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (usize, usize) = (
                    a.trim().parse().map_err(|_| bad())?,
                    b.trim().parse().map_err(|_| bad())?,
                );
                if a > b {
                    return Err(bad());
                }
                cpus.extend(a..=b);
            }
            None => cpus.push(part.parse().map_err(|_| bad())?),
        }
    }
    if cpus.is_empty() || cpus.iter().any(|&c| c >= libc::CPU_SETSIZE as usize) {
        return Err(bad());
    }
    Ok(cpus)
}

fn var(name: &str) -> Option<(String, String)> {
    std::env::var(name)
        .ok()
        .filter(|v| !v.trim().is_empty())
        .map(|v| (name.to_owned(), v))
}

/// The per-role variable if set, else the global one.
fn role_var(base: &str, role: &str) -> Option<(String, String)> {
    var(&format!("{base}_{}", role.to_ascii_uppercase())).or_else(|| var(base))
}

impl Tuning {
    /// What the environment asks of the process with role name `role` (`fusion`, `guidance`,
    /// `flow`, …).
    pub fn from_env(role: &str) -> Result<Self, TuningError> {
        let cpus = match role_var(CPU_ENV, role) {
            Some((k, v)) => Some(parse_cpus(&k, &v)?),
            None => None,
        };
        let fifo_priority = match role_var(RT_PRIO_ENV, role) {
            Some((k, v)) => {
                let p: i32 = v.trim().parse().map_err(|_| TuningError::Malformed {
                    var: k.clone(),
                    value: v.clone(),
                    expected: "a SCHED_FIFO priority 1..=99",
                })?;
                if !(1..=99).contains(&p) {
                    return Err(TuningError::Malformed {
                        var: k,
                        value: v,
                        expected: "a SCHED_FIFO priority 1..=99",
                    });
                }
                Some(p)
            }
            None => None,
        };
        let mlockall = match var(MLOCKALL_ENV) {
            Some((_, v)) if v == "1" || v.eq_ignore_ascii_case("true") => true,
            Some((_, v)) if v == "0" || v.eq_ignore_ascii_case("false") => false,
            Some((k, v)) => {
                return Err(TuningError::Malformed {
                    var: k,
                    value: v,
                    expected: "1 or 0",
                });
            }
            None => false,
        };
        Ok(Self {
            cpus,
            fifo_priority,
            mlockall,
        })
    }

    pub fn is_empty(&self) -> bool {
        self.cpus.is_none() && self.fifo_priority.is_none() && !self.mlockall
    }

    /// Applies every requested knob to the calling thread / process; the first refusal is
    /// returned (nothing is skipped silently).
    pub fn apply(&self) -> Result<(), TuningError> {
        if let Some(cpus) = &self.cpus {
            set_affinity(cpus)?;
        }
        if let Some(p) = self.fifo_priority {
            set_fifo(p)?;
        }
        if self.mlockall {
            lock_memory()?;
        }
        Ok(())
    }

    /// One line for the log: `cpu [1], SCHED_FIFO 50, mlockall`.
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        if let Some(c) = &self.cpus {
            parts.push(format!("cpu {c:?}"));
        }
        if let Some(p) = self.fifo_priority {
            parts.push(format!("SCHED_FIFO {p}"));
        }
        if self.mlockall {
            parts.push("mlockall".into());
        }
        parts.join(", ")
    }
}

/// Pins the calling thread (and the threads it creates later) to `cpus`.
pub fn set_affinity(cpus: &[usize]) -> Result<(), TuningError> {
    // SAFETY: an all-zero cpu_set_t is a valid empty set; CPU_SET only writes inside it and
    // every index was checked against CPU_SETSIZE by the caller's parse (checked again here).
    let r = unsafe {
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        for &c in cpus {
            if c >= libc::CPU_SETSIZE as usize {
                return Err(TuningError::Affinity {
                    cpus: cpus.to_vec(),
                    errno: libc::EINVAL,
                });
            }
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set)
    };
    if r != 0 {
        return Err(TuningError::Affinity {
            cpus: cpus.to_vec(),
            errno: last_errno(),
        });
    }
    Ok(())
}

fn rlimit(resource: libc::__rlimit_resource_t) -> u64 {
    let mut l = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: `l` is a valid out-pointer.
    if unsafe { libc::getrlimit(resource, &mut l) } == 0 {
        l.rlim_cur
    } else {
        0
    }
}

/// SCHED_FIFO at `priority` for the calling thread.
pub fn set_fifo(priority: i32) -> Result<(), TuningError> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: `param` is a valid sched_param; pid 0 = the calling thread.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        return Err(TuningError::Fifo {
            priority,
            errno: last_errno(),
            rlimit_rtprio: rlimit(libc::RLIMIT_RTPRIO),
        });
    }
    Ok(())
}

/// Locks every current and future page of the process in RAM.
pub fn lock_memory() -> Result<(), TuningError> {
    // SAFETY: no pointers involved.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
        return Err(TuningError::Mlockall {
            errno: last_errno(),
            rlimit_memlock: rlimit(libc::RLIMIT_MEMLOCK),
        });
    }
    Ok(())
}

/// Whether SCHED_FIFO at `priority` is permitted here: tried on the calling thread, then the
/// previous policy restored. For a launcher that checks before it starts anything.
pub fn check_fifo(priority: i32) -> Result<(), TuningError> {
    // SAFETY: queries and restores the calling thread's own policy.
    unsafe {
        let old_policy = libc::sched_getscheduler(0);
        let mut old = libc::sched_param { sched_priority: 0 };
        libc::sched_getparam(0, &mut old);
        set_fifo(priority)?;
        libc::sched_setscheduler(0, old_policy.max(0), &old);
    }
    Ok(())
}

/// CPU time (user + system, ns) and peak resident set size (kB) of this process so far.
pub fn rusage_self() -> (u64, u64) {
    // SAFETY: an all-zero rusage is valid; getrusage fills it.
    let mut u: libc::rusage = unsafe { core::mem::zeroed() };
    // SAFETY: valid out-pointer.
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } != 0 {
        return (0, 0);
    }
    let tv = |t: libc::timeval| t.tv_sec as u64 * 1_000_000_000 + t.tv_usec as u64 * 1000;
    (tv(u.ru_utime) + tv(u.ru_stime), u.ru_maxrss.max(0) as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_lists_parse_and_bad_ones_name_the_variable() {
        assert_eq!(parse_cpus("X", "1").unwrap(), vec![1]);
        assert_eq!(parse_cpus("X", "0, 2").unwrap(), vec![0, 2]);
        assert_eq!(parse_cpus("X", "0-3").unwrap(), vec![0, 1, 2, 3]);
        for bad in ["", "a", "3-1", "1,,2", "99999"] {
            let e = parse_cpus("AGRILOC_CPU_FUSION", bad).unwrap_err();
            assert!(e.to_string().starts_with("AGRILOC_CPU_FUSION="), "{e}");
        }
    }

    #[test]
    fn affinity_to_a_missing_cpu_is_refused_with_the_cpu_count() {
        let e = set_affinity(&[1000]).unwrap_err();
        assert!(matches!(e, TuningError::Affinity { .. }));
        assert!(e.to_string().contains("this machine has CPUs 0.."), "{e}");
        // CPU 0 exists everywhere (unless a cpuset excludes it, which CI does not do).
        set_affinity(&(0..online_cpus()).collect::<Vec<_>>()).unwrap();
    }

    #[test]
    fn fifo_refusal_says_how_to_allow_it() {
        let e = TuningError::Fifo {
            priority: 50,
            errno: libc::EPERM,
            rlimit_rtprio: 0,
        };
        let s = e.to_string();
        assert!(
            s.contains("SCHED_FIFO priority 50 not permitted (EPERM"),
            "{s}"
        );
        assert!(
            s.contains("CAP_SYS_NICE") && s.contains("ulimit -r 50"),
            "{s}"
        );
    }

    #[test]
    fn rusage_reports_cpu_and_a_plausible_peak_rss() {
        let mut x = 0u64;
        for i in 0..2_000_000u64 {
            x = x.wrapping_mul(31).wrapping_add(i);
        }
        std::hint::black_box(x);
        let (cpu_ns, rss_kb) = rusage_self();
        assert!(cpu_ns > 0);
        assert!(rss_kb > 100 && rss_kb < 10_000_000, "{rss_kb}");
    }
}
