//! Segments: how every agriloc file writer keeps a file that exists untouched.
//!
//! A log file that exists is never truncated. A writer that finds its path taken (a restarted
//! logger or producer, a second run into the same directory) writes the next *segment* instead:
//! `run.mcap`, `run.1.mcap`, `run.2.mcap`, … — `flow.cap`, `flow.1.cap`, … Every segment is
//! created with `O_CREAT | O_EXCL`, so nothing recorded can be overwritten, also when two writers
//! race for the same name; the readers (`agriloc log`, the replay backends) read every segment of
//! a base path, in segment order, as one run.
//!
//! The MCAP logger (`consumers::logfile`) and the capture writers of every producer
//! (`agriloc_producer_runtime::capture`, the GNSS capture) share this one definition.

use std::path::{Path, PathBuf};

/// Most segments one base path may have (a bound, so a full directory cannot loop for ever).
pub const MAX_SEGMENTS: u32 = 10_000;

/// The path of segment `k` of a run written to `base`: `run.mcap`, `run.1.mcap`, `run.2.mcap`, …
pub fn segment_path(base: &Path, k: u32) -> PathBuf {
    if k == 0 {
        return base.to_path_buf();
    }
    let stem = base
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = match base.extension() {
        Some(ext) => format!("{stem}.{k}.{}", ext.to_string_lossy()),
        None => format!("{stem}.{k}"),
    };
    base.with_file_name(name)
}

/// The base path and segment index of a segment path (`run.3.mcap` → (`run.mcap`, 3)); a path
/// that is not a numbered segment is segment 0 of itself.
pub fn segment_of(path: &Path) -> (PathBuf, u32) {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    if let Some((base_stem, digits)) = stem.rsplit_once('.')
        && let Ok(k) = digits.parse::<u32>()
        && k > 0
        && !base_stem.is_empty()
        && digits == k.to_string()
    {
        let name = match path.extension() {
            Some(ext) => format!("{base_stem}.{}", ext.to_string_lossy()),
            None => base_stem.to_owned(),
        };
        return (path.with_file_name(name), k);
    }
    (path.to_path_buf(), 0)
}

/// Why a new segment could not be created.
#[derive(Debug)]
pub enum SegmentError {
    /// Every name up to [`MAX_SEGMENTS`] exists.
    Exhausted(PathBuf),
    Io(PathBuf, std::io::Error),
}

impl SegmentError {
    /// The path at fault.
    pub fn path(&self) -> &Path {
        match self {
            Self::Exhausted(p) | Self::Io(p, _) => p,
        }
    }
}

impl std::fmt::Display for SegmentError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Exhausted(p) => write!(
                f,
                "{}: {MAX_SEGMENTS} segments exist already; choose another path",
                p.display()
            ),
            Self::Io(p, e) => write!(f, "cannot create {}: {e}", p.display()),
        }
    }
}

impl std::error::Error for SegmentError {}

/// For the one-line start-up errors of the processes.
impl From<SegmentError> for String {
    fn from(e: SegmentError) -> Self {
        e.to_string()
    }
}

/// A freshly created segment file.
#[derive(Debug)]
pub struct NewSegment {
    pub file: std::fs::File,
    pub path: PathBuf,
    pub index: u32,
}

/// Creates the next segment of `base` (any of its segments may be given) with
/// `O_CREAT | O_EXCL`: an existing file is never opened for writing, so nothing recorded can be
/// truncated or overwritten, also when two writers race for the same name. The new segment
/// comes after every existing one (segment order is the order they were written in, also when
/// an earlier one was removed).
pub fn create_segment(base: &Path) -> Result<NewSegment, SegmentError> {
    let (base, _) = segment_of(base);
    let first = existing_segments(&base)
        .last()
        .map_or(0, |(k, _)| k.saturating_add(1));
    for k in first..MAX_SEGMENTS {
        let path = segment_path(&base, k);
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
        {
            Ok(file) => {
                return Ok(NewSegment {
                    file,
                    path,
                    index: k,
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(SegmentError::Io(path, e)),
        }
    }
    Err(SegmentError::Exhausted(base))
}

/// The segment index of the file name `name` among the segments of `base` (the exact inverse
/// of [`segment_path`], also for a base without an extension: `x`, `x.1`, `x.2`, …).
fn index_in(base: &Path, name: &std::ffi::OsStr) -> Option<u32> {
    if Some(name) == base.file_name() {
        return Some(0);
    }
    let name = name.to_str()?;
    let stem = base.file_stem()?.to_str()?;
    let rest = name.strip_prefix(stem)?.strip_prefix('.')?;
    let digits = match base.extension() {
        Some(ext) => rest.strip_suffix(ext.to_str()?)?.strip_suffix('.')?,
        None => rest,
    };
    let k = digits.parse::<u32>().ok()?;
    (k > 0 && digits == k.to_string()).then_some(k)
}

/// Every existing segment of the run `path` belongs to (any of its segments may be given), in
/// segment order: (index, path).
pub fn existing_segments(path: &Path) -> Vec<(u32, PathBuf)> {
    let (base, _) = segment_of(path);
    let dir = match base.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let mut out: Vec<(u32, PathBuf)> = std::fs::read_dir(&dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name();
            index_in(&base, &name).map(|k| (k, base.with_file_name(name)))
        })
        .collect();
    out.sort();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_are_numbered_and_created_exclusively_after_the_last() {
        let base = Path::new("/d/flow.cap");
        assert_eq!(segment_path(base, 0), base);
        assert_eq!(segment_path(base, 2), Path::new("/d/flow.2.cap"));
        assert_eq!(segment_of(Path::new("/d/flow.2.cap")), (base.into(), 2));
        assert_eq!(segment_path(Path::new("/d/x"), 1), Path::new("/d/x.1"));
        for (name, k) in [("flow.cap", Some(0)), ("flow.12.cap", Some(12))] {
            assert_eq!(index_in(base, name.as_ref()), k, "{name}");
        }
        for name in [
            "flow.0.cap",
            "flow.01.cap",
            "flow.x.cap",
            "flow.1.mcap",
            "flow.1",
            "f.1.cap",
        ] {
            assert_eq!(index_in(base, name.as_ref()), None, "{name}");
        }
        assert_eq!(index_in(Path::new("/d/x"), "x.3".as_ref()), Some(3));

        let dir = std::env::temp_dir().join(format!("agriloc-segment-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let base = dir.join("flow.cap");
        let first = create_segment(&base).unwrap();
        assert_eq!((first.index, &first.path), (0, &base));
        std::fs::write(&base, b"recorded").unwrap();
        let second = create_segment(&base).unwrap();
        assert_eq!((second.index, &second.path), (1, &dir.join("flow.1.cap")));
        assert_eq!(std::fs::read(&base).unwrap(), b"recorded");
        // An earlier segment removed: the new one still comes after the last.
        std::fs::remove_file(&base).unwrap();
        assert_eq!(create_segment(&base).unwrap().index, 2);
        let ks: Vec<u32> = existing_segments(&base).iter().map(|s| s.0).collect();
        assert_eq!(ks, [1, 2]);
        // A base without an extension: `x`, `x.1`, …
        let bare = dir.join("x");
        assert_eq!(create_segment(&bare).unwrap().index, 0);
        assert_eq!(create_segment(&bare).unwrap().path, dir.join("x.1"));
        assert_eq!(existing_segments(&bare).len(), 2);
        // A directory that is not there: the error names the path.
        let e = create_segment(&dir.join("none/flow.cap")).unwrap_err();
        assert_eq!(e.path(), dir.join("none/flow.cap"));
        assert!(e.to_string().contains("none/flow.cap"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
