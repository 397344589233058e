//! The agriloc MCAP log format: writer and reader.
//!
//! # Format
//! * One MCAP channel per service. The topic is the service path without the namespace
//!   (`sensor/gnss`, `fusion/pose`, `health/fusion`, …); channel metadata holds the namespace,
//!   the full iceoryx2 service name, the type name and its size in bytes.
//! * Message encoding [`MESSAGE_ENCODING`] (`agriloc-repr-c`): each message is the exact bytes of
//!   the `#[repr(C)]` sample as it lay in shared memory ([`shm_types::Message::as_bytes`]; the
//!   types are padding-free, so every byte is defined), in the writer's byte order (recorded in the
//!   `agriloc.run` metadata as `endianness`; little-endian on x86-64 and aarch64). Decode with
//!   [`shm_types::Message::from_bytes`] or [`LogRecord::decode`].
//! * Schema: name = the pinned, versioned type name (`agriloc::FusedPose/v3`), encoding
//!   [`SCHEMA_ENCODING`] (`agriloc-layout-json`), data = the type's byte layout as JSON: every
//!   field's name, offset, element type and count, and the nested structs' layouts
//!   ([`crate::layout`]), enough to decode a log without agriloc (e.g. as a numpy structured
//!   dtype). A layout change bumps the `/vN` suffix.
//! * Message header: `log_time` = the logger's receive time, `publish_time` = the sample's
//!   `t_pub_ns`, both CLOCK_MONOTONIC ns (the `agriloc.run` metadata gives the wall-clock time of
//!   a monotonic instant to convert); `sequence` = the low 32 bits of the sample's `seq` (the full
//!   64-bit value is in the bytes).
//! * Metadata `agriloc.run` (at the start): namespace, agriloc version, start time (monotonic,
//!   Unix and UTC), logger pid, endianness. Metadata `agriloc.logger.summary` (at the end): per
//!   service the samples received, written, dropped (queue overflow) and sequence gaps.
//! * Chunks are zstd-compressed by default (`--compression none|lz4|zstd`), with CRCs.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::{Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::records::{MessageHeader, Metadata, Record};
use mcap::{Compression, WriteOptions};
use shm_types::service::{FLOW, FUSION_STATE, GNSS, MAG, ODOM, POSE, ServiceSpec, TRUTH, health};
use shm_types::{Message, Role};

/// Message encoding of every channel: the raw bytes of the `#[repr(C)]` sample.
pub const MESSAGE_ENCODING: &str = "agriloc-repr-c";
/// Encoding of the schema records: the type's byte layout as JSON ([`crate::layout`]).
pub const SCHEMA_ENCODING: &str = "agriloc-layout-json";
/// MCAP profile of the file header.
pub const PROFILE: &str = "agriloc";
/// Name of the metadata record written at the start.
pub const METADATA_RUN: &str = "agriloc.run";
/// Name of the metadata record written at the end.
pub const METADATA_SUMMARY: &str = "agriloc.logger.summary";

/// A service the logger records.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoggedService {
    /// Path below the namespace: the MCAP topic.
    pub path: &'static str,
    pub type_name: &'static str,
    pub size_bytes: usize,
}

impl LoggedService {
    pub fn of<T: Message>(spec: &ServiceSpec<T>) -> Self {
        Self {
            path: spec.path,
            type_name: T::TYPE_NAME,
            size_bytes: size_of::<T>(),
        }
    }
}

/// Every service of the pipeline: the six streams, fusion's state, then `health/<role>` for every role.
pub fn logged_services() -> Vec<LoggedService> {
    let mut v = vec![
        LoggedService::of(&GNSS),
        LoggedService::of(&FLOW),
        LoggedService::of(&MAG),
        LoggedService::of(&ODOM),
        LoggedService::of(&POSE),
        LoggedService::of(&TRUTH),
        LoggedService::of(&FUSION_STATE),
    ];
    v.extend(Role::ALL.iter().map(|r| LoggedService::of(&health(*r))));
    v
}

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LogCompression {
    None,
    Lz4,
    #[default]
    Zstd,
}

impl std::str::FromStr for LogCompression {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "none" => Ok(Self::None),
            "lz4" => Ok(Self::Lz4),
            "zstd" => Ok(Self::Zstd),
            other => Err(format!(
                "unknown compression {other:?}: use none, lz4 or zstd"
            )),
        }
    }
}

/// Writes the agriloc MCAP format to any seekable sink.
pub struct LogWriter<W: Write + Seek> {
    mcap: mcap::Writer<W>,
    /// MCAP channel id per logged-service index.
    channels: Vec<u16>,
}

impl<W: Write + Seek> LogWriter<W> {
    /// Writes the header, one schema per type, one channel per service and the `agriloc.run`
    /// metadata (`run` entries are added to the standard ones).
    pub fn new(
        sink: W,
        compression: LogCompression,
        namespace: &str,
        services: &[LoggedService],
        run: &BTreeMap<String, String>,
    ) -> Result<Self, String> {
        let opts = WriteOptions::new()
            .profile(PROFILE)
            .library(format!(
                "agriloc-logger/{} {}",
                env!("CARGO_PKG_VERSION"),
                mcap::LIBRARY_IDENTIFIER
            ))
            .compression(match compression {
                LogCompression::None => None,
                LogCompression::Lz4 => Some(Compression::Lz4),
                LogCompression::Zstd => Some(Compression::Zstd),
            })
            // Compress in the writer thread itself: the machine's cores belong to the pipeline.
            .compression_threads(0);
        let mut mcap = opts.create(sink).map_err(|e| format!("MCAP header: {e}"))?;
        let mut channels = Vec::with_capacity(services.len());
        for s in services {
            let schema = mcap
                .add_schema(s.type_name, SCHEMA_ENCODING, schema_text(s).as_bytes())
                .map_err(|e| format!("MCAP schema {}: {e}", s.type_name))?;
            let mut meta = BTreeMap::new();
            meta.insert("namespace".to_owned(), namespace.to_owned());
            meta.insert("service".to_owned(), format!("{namespace}/{}", s.path));
            meta.insert("type_name".to_owned(), s.type_name.to_owned());
            meta.insert("size_bytes".to_owned(), s.size_bytes.to_string());
            let id = mcap
                .add_channel(schema, s.path, MESSAGE_ENCODING, &meta)
                .map_err(|e| format!("MCAP channel {}: {e}", s.path))?;
            channels.push(id);
        }
        let mut metadata = run_metadata(namespace);
        metadata.extend(run.iter().map(|(k, v)| (k.clone(), v.clone())));
        mcap.write_metadata(&Metadata {
            name: METADATA_RUN.to_owned(),
            metadata,
        })
        .map_err(|e| format!("MCAP metadata: {e}"))?;
        Ok(Self { mcap, channels })
    }

    /// Appends one sample of the service with index `service` (into the `services` given to
    /// [`LogWriter::new`]).
    pub fn write(
        &mut self,
        service: usize,
        log_time_ns: u64,
        publish_time_ns: u64,
        seq: u64,
        bytes: &[u8],
    ) -> Result<(), String> {
        let channel_id = *self
            .channels
            .get(service)
            .ok_or_else(|| format!("no logged service with index {service}"))?;
        self.mcap
            .write_to_known_channel(
                &MessageHeader {
                    channel_id,
                    sequence: seq as u32, // low 32 bits; the full seq is in the bytes
                    log_time: log_time_ns,
                    publish_time: publish_time_ns,
                },
                bytes,
            )
            .map_err(|e| format!("MCAP write: {e}"))
    }

    /// Closes the current chunk and flushes it to the sink: a crash after this loses nothing
    /// written before.
    pub fn flush(&mut self) -> Result<(), String> {
        self.mcap.flush().map_err(|e| format!("MCAP flush: {e}"))
    }

    /// Writes the `agriloc.logger.summary` metadata, the summary section and the footer; returns
    /// the sink.
    pub fn finish(mut self, summary: BTreeMap<String, String>) -> Result<W, String> {
        self.mcap
            .write_metadata(&Metadata {
                name: METADATA_SUMMARY.to_owned(),
                metadata: summary,
            })
            .map_err(|e| format!("MCAP summary metadata: {e}"))?;
        self.mcap
            .finish()
            .map_err(|e| format!("MCAP finish: {e}"))?;
        Ok(self.mcap.into_inner())
    }
}

fn schema_text(s: &LoggedService) -> String {
    crate::layout::schema_json(s.type_name).unwrap_or_else(|| {
        format!(
            "{{\"type_name\": \"{}\", \"size\": {}}}",
            s.type_name, s.size_bytes
        )
    })
}

fn run_metadata(namespace: &str) -> BTreeMap<String, String> {
    let mono = shm_types::clock::monotonic_ns();
    let unix_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let mut m = BTreeMap::new();
    m.insert("namespace".to_owned(), namespace.to_owned());
    m.insert(
        "agriloc_version".to_owned(),
        env!("CARGO_PKG_VERSION").to_owned(),
    );
    m.insert("start_monotonic_ns".to_owned(), mono.to_string());
    m.insert("start_unix_ns".to_owned(), unix_ns.to_string());
    m.insert("start_time_utc".to_owned(), utc_rfc3339(unix_ns));
    m.insert("logger_pid".to_owned(), std::process::id().to_string());
    m.insert(
        "endianness".to_owned(),
        if cfg!(target_endian = "little") {
            "little"
        } else {
            "big"
        }
        .to_owned(),
    );
    m.insert("message_encoding".to_owned(), MESSAGE_ENCODING.to_owned());
    m.insert("time_base".to_owned(), "CLOCK_MONOTONIC ns".to_owned());
    m
}

/// `YYYY-MM-DDThh:mm:ss.mmmZ` of a Unix time in ns.
pub fn utc_rfc3339(unix_ns: u64) -> String {
    let t = agriloc_defs::civil::UtcTime::of_unix_s(unix_ns / 1_000_000_000);
    format!("{t}.{:03}Z", (unix_ns / 1_000_000) % 1000)
}

// ---------------------------------------------------------------------------------------------
// Reading
// ---------------------------------------------------------------------------------------------

/// One logged sample, in file order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogRecord {
    /// Service path without the namespace (the MCAP topic), e.g. `sensor/gnss`.
    pub service: Arc<str>,
    /// The schema name: the pinned type name, e.g. `agriloc::GnssFix/v1`.
    pub type_name: Arc<str>,
    /// The logger's receive time (CLOCK_MONOTONIC ns).
    pub log_time_ns: u64,
    /// The sample's `t_pub_ns`.
    pub publish_time_ns: u64,
    /// Low 32 bits of the sample's `seq`.
    pub sequence: u32,
    /// The sample's bytes, exactly as they were in shared memory.
    pub bytes: Vec<u8>,
}

impl LogRecord {
    /// The sample as `T`, if this record holds a `T` (type name and size must match).
    pub fn decode<T: Message>(&self) -> Option<T> {
        if &*self.type_name != T::TYPE_NAME {
            return None;
        }
        T::from_bytes(&self.bytes)
    }
}

/// A logged sample, typed by its service.
// By value: a replay handles one at a time, and boxing the 480-byte pose would allocate per pose.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum LoggedSample {
    Gnss(shm_types::GnssFix),
    Flow(shm_types::FlowSample),
    Mag(shm_types::MagSample),
    Odom(shm_types::WheelOdom),
    Pose(shm_types::FusedPose),
    Truth(shm_types::GroundTruth),
    /// Fusion's published state (warm-start source and replay start record).
    State(shm_types::FusionState),
    /// A health report and the role whose `health/<role>` service carried it (boxed: 3.7 KB).
    Health(Role, Box<shm_types::Health>),
}

impl LogRecord {
    /// The sample, typed by its service (`None` for a service or size agriloc does not know):
    /// what a replay through the fusion core iterates over.
    pub fn typed(&self) -> Option<LoggedSample> {
        Some(match &*self.service {
            p if p == GNSS.path => LoggedSample::Gnss(self.decode()?),
            p if p == FLOW.path => LoggedSample::Flow(self.decode()?),
            p if p == MAG.path => LoggedSample::Mag(self.decode()?),
            p if p == ODOM.path => LoggedSample::Odom(self.decode()?),
            p if p == POSE.path => LoggedSample::Pose(self.decode()?),
            p if p == TRUTH.path => LoggedSample::Truth(self.decode()?),
            p if p == FUSION_STATE.path => LoggedSample::State(self.decode()?),
            p => {
                let role = Role::ALL.into_iter().find(|r| health(*r).path == p)?;
                LoggedSample::Health(role, Box::new(self.decode()?))
            }
        })
    }
}

/// A channel of the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogChannel {
    pub service: Arc<str>,
    pub type_name: Arc<str>,
    pub message_encoding: String,
    pub metadata: BTreeMap<String, String>,
    /// The schema record's encoding and data ([`SCHEMA_ENCODING`]: the layout as JSON).
    pub schema_encoding: String,
    pub schema: Vec<u8>,
}

/// A whole log in memory.
#[derive(Debug, Clone, Default)]
pub struct LogReader {
    /// Every message, in file order (= the logger's receive order).
    pub records: Vec<LogRecord>,
    /// Every metadata record (name, entries), in file order.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Channels by MCAP channel id.
    pub channels: BTreeMap<u16, LogChannel>,
}

/// Reads a complete agriloc MCAP log (chunk CRCs checked). A file that was not finished cleanly
/// (the logger was killed) is an error; use [`read_log_recover`] for what it holds.
pub fn read_log(path: impl AsRef<Path>) -> Result<LogReader, String> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    LogReader::from_bytes(&bytes).map_err(|e| format!("{}: {e}", path.display()))
}

/// Reads what an unfinished log holds: every record up to the first damaged one, and the reason
/// reading stopped (`None` for a complete file).
pub fn read_log_recover(path: impl AsRef<Path>) -> Result<(LogReader, Option<String>), String> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(LogReader::parse(&bytes, true))
}

impl LogReader {
    /// Parses a complete log held in memory.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, String> {
        match Self::parse(bytes, false) {
            (r, None) => Ok(r),
            (r, Some(e)) => Err(format!("{e} (after {} messages)", r.records.len())),
        }
    }

    fn parse(bytes: &[u8], lenient: bool) -> (Self, Option<String>) {
        use mcap::read::{ChunkFlattener, Options};
        let mut out = Self::default();
        let options = if lenient {
            Options::ValidateChunkCrcs | Options::IgnoreEndMagic
        } else {
            Options::ValidateChunkCrcs.into()
        };
        let reader = match ChunkFlattener::new_with_options(bytes, options) {
            Ok(r) => r,
            Err(e) => return (out, Some(format!("not an MCAP file: {e}"))),
        };
        let mut schemas: BTreeMap<u16, (Arc<str>, String, Vec<u8>)> = BTreeMap::new();
        for rec in reader {
            let rec = match rec {
                Ok(r) => r,
                Err(e) => return (out, Some(format!("damaged record: {e}"))),
            };
            match rec {
                Record::Schema { header, data } => {
                    schemas.entry(header.id).or_insert_with(|| {
                        (
                            Arc::from(header.name.as_str()),
                            header.encoding,
                            data.into_owned(),
                        )
                    });
                }
                Record::Channel(c) => {
                    if out.channels.contains_key(&c.id) {
                        continue; // repeated in the summary section
                    }
                    let (type_name, schema_encoding, schema) = schemas
                        .get(&c.schema_id)
                        .cloned()
                        .unwrap_or_else(|| (Arc::from(""), String::new(), Vec::new()));
                    out.channels.insert(
                        c.id,
                        LogChannel {
                            service: Arc::from(c.topic.as_str()),
                            type_name,
                            message_encoding: c.message_encoding,
                            metadata: c.metadata,
                            schema_encoding,
                            schema,
                        },
                    );
                }
                Record::Message { header, data } => {
                    let Some(ch) = out.channels.get(&header.channel_id) else {
                        return (
                            out,
                            Some(format!("message on unknown channel {}", header.channel_id)),
                        );
                    };
                    out.records.push(LogRecord {
                        service: ch.service.clone(),
                        type_name: ch.type_name.clone(),
                        log_time_ns: header.log_time,
                        publish_time_ns: header.publish_time,
                        sequence: header.sequence,
                        bytes: match data {
                            Cow::Borrowed(b) => b.to_vec(),
                            Cow::Owned(b) => b,
                        },
                    });
                }
                Record::Metadata(m) => out.metadata.push((m.name, m.metadata)),
                _ => {}
            }
        }
        (out, None)
    }

    /// The first metadata record called `name`.
    pub fn metadata(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, m)| m)
    }

    /// Records of one service, in file order.
    pub fn records_of<'a>(&'a self, service: &'a str) -> impl Iterator<Item = &'a LogRecord> + 'a {
        self.records.iter().filter(move |r| &*r.service == service)
    }

    /// Every sample of `spec`'s service decoded as `T`, in file order. Fails, naming the record,
    /// if one does not hold a `T`.
    pub fn samples<T: Message>(&self, spec: &ServiceSpec<T>) -> Result<Vec<T>, String> {
        self.records
            .iter()
            .enumerate()
            .filter(|(_, r)| &*r.service == spec.path)
            .map(|(i, r)| {
                r.decode::<T>().ok_or_else(|| {
                    format!(
                        "record {i} on {} is a {} of {} bytes, not a {} of {} bytes",
                        r.service,
                        r.type_name,
                        r.bytes.len(),
                        T::TYPE_NAME,
                        size_of::<T>()
                    )
                })
            })
            .collect()
    }
}

/// Per-service statistics of a log, computed from the sample headers in the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceInfo {
    pub service: Arc<str>,
    pub type_name: Arc<str>,
    pub records: u64,
    /// Sequence numbers missing inside one publisher's stream (from the headers in the bytes).
    pub gaps: u64,
    pub publishers_seen: u64,
    pub duplicates: u64,
    /// Records too short to hold a sample header.
    pub malformed: u64,
    pub first_log_time_ns: u64,
    pub last_log_time_ns: u64,
}

/// The [`SampleHeader`](shm_types::SampleHeader) every sample starts with, read from its bytes.
pub fn header_of(bytes: &[u8]) -> Option<shm_types::SampleHeader> {
    let u64_at = |o: usize| -> Option<u64> {
        Some(u64::from_ne_bytes(bytes.get(o..o + 8)?.try_into().ok()?))
    };
    Some(shm_types::SampleHeader {
        seq: u64_at(0)?,
        t_meas_ns: u64_at(8)?,
        t_pub_ns: u64_at(16)?,
        producer_pid: u32::from_ne_bytes(bytes.get(24..28)?.try_into().ok()?),
        backend: *bytes.get(28)?,
        source: *bytes.get(29)?,
        _reserved: [*bytes.get(30)?, *bytes.get(31)?],
    })
}

impl LogReader {
    /// Records, gaps and time span per service, in channel order (channels without records
    /// included).
    pub fn service_info(&self) -> Vec<ServiceInfo> {
        let mut out: Vec<(ServiceInfo, shm_types::SeqTracker)> = self
            .channels
            .values()
            .map(|c| {
                (
                    ServiceInfo {
                        service: c.service.clone(),
                        type_name: c.type_name.clone(),
                        records: 0,
                        gaps: 0,
                        publishers_seen: 0,
                        duplicates: 0,
                        malformed: 0,
                        first_log_time_ns: 0,
                        last_log_time_ns: 0,
                    },
                    shm_types::SeqTracker::default(),
                )
            })
            .collect();
        for r in &self.records {
            let Some((info, seq)) = out.iter_mut().find(|(i, _)| i.service == r.service) else {
                continue;
            };
            if info.records == 0 {
                info.first_log_time_ns = r.log_time_ns;
            }
            info.records += 1;
            info.last_log_time_ns = r.log_time_ns;
            match header_of(&r.bytes) {
                Some(h) => {
                    seq.observe(&h);
                }
                None => info.malformed += 1,
            }
        }
        out.into_iter()
            .map(|(mut i, s)| {
                i.gaps = s.gaps;
                i.publishers_seen = s.publishers_seen;
                i.duplicates = s.duplicates;
                i
            })
            .collect()
    }

    /// A human-readable description: run metadata, and per service records, gaps, rate.
    pub fn describe(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        for (name, m) in &self.metadata {
            let _ = writeln!(s, "{name}:");
            for (k, v) in m {
                // Per-service summary entries appear in the table below.
                if name != METADATA_SUMMARY || !k.contains('.') {
                    let _ = writeln!(s, "  {k} = {v}");
                }
            }
        }
        let _ = writeln!(
            s,
            "{:<20} {:<26} {:>9} {:>6} {:>5} {:>8} {:>9} {:>8}",
            "service", "type", "records", "gaps", "pubs", "dropped", "span s", "rate Hz"
        );
        let summary = self.metadata(METADATA_SUMMARY);
        for i in self.service_info() {
            // Samples the logger received but could not queue (from its summary, if closed).
            let dropped = summary
                .and_then(|m| m.get(&format!("{}.dropped", i.service)))
                .map_or("?", |v| v.as_str());
            let span = i.last_log_time_ns.saturating_sub(i.first_log_time_ns) as f64 * 1e-9;
            let rate = if span > 0.0 {
                i.records.saturating_sub(1) as f64 / span
            } else {
                0.0
            };
            let _ = writeln!(
                s,
                "{:<20} {:<26} {:>9} {:>6} {:>5} {:>8} {:>9.2} {:>8.1}",
                i.service, i.type_name, i.records, i.gaps, i.publishers_seen, dropped, span, rate
            );
        }
        s
    }
}

// ---------------------------------------------------------------------------------------------
// Segments: one file per logger generation, read back as one run
// ---------------------------------------------------------------------------------------------

/// The MCAP magic that ends a finished file (and starts every file).
const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";
pub use shm_types::segment::{
    MAX_SEGMENTS, NewSegment, SegmentError, create_segment, existing_segments, segment_of,
    segment_path,
};

/// True if the file ends with the MCAP magic (its writer finished it).
pub fn is_finished(path: &Path) -> std::io::Result<bool> {
    use std::io::{Read, SeekFrom};
    let mut f = std::fs::File::open(path)?;
    let len = f.metadata()?.len();
    if len < 2 * MCAP_MAGIC.len() as u64 {
        return Ok(false);
    }
    f.seek(SeekFrom::End(-(MCAP_MAGIC.len() as i64)))?;
    let mut tail = [0u8; 8];
    f.read_exact(&mut tail)?;
    Ok(tail == MCAP_MAGIC)
}

/// The `agriloc.run` metadata of a log file (it is written right after the schemas and
/// channels, so also an unfinished file has it): the top-level records are walked up to it,
/// no chunk is decompressed.
pub fn run_metadata_of(path: &Path) -> Option<BTreeMap<String, String>> {
    ChunkIndex::walk(path, true).ok()?.run_metadata
}

/// The newest sample of each service in a log segment, as (service path → producer pid, seq),
/// read from the segment's last complete chunks only: a restarted logger skips what its killed
/// predecessor's segment already holds of the history it receives again, without reading a long
/// run's segment whole. The top-level records are walked by their length prefixes (seeking over
/// their bodies); only the channels and up to `max_chunks` chunks from the end are read. A
/// partial record at the end (a killed logger's open chunk) ends the walk; a service with no
/// record in those chunks is absent from the result.
pub fn newest_samples(
    path: &Path,
    max_chunks: usize,
) -> Result<BTreeMap<String, (u32, u64)>, String> {
    let mut index = ChunkIndex::read(path)?;
    let mut topics = std::mem::take(&mut index.topics);
    let chunks = std::mem::take(&mut index.chunks);
    // The channels are written before the first message: in the header section, or at the
    // start of the first chunk.
    let first = match chunks.first() {
        Some(&(at, n)) => chunk_messages(&index.body(at, n)?, &mut topics),
        None => Vec::new(),
    };
    let mut newest: BTreeMap<String, (u32, u64)> = BTreeMap::new();
    for (k, &(at, n)) in chunks.iter().enumerate().rev().take(max_chunks.max(1)) {
        let msgs = if k == 0 {
            first.clone()
        } else {
            chunk_messages(&index.body(at, n)?, &mut topics)
        };
        // The last record of a service in file order is its newest.
        for &(ch, pid, seq) in msgs.iter().rev() {
            if let Some(t) = topics.get(&ch)
                && !newest.contains_key(t)
            {
                newest.insert(t.clone(), (pid, seq));
            }
        }
        if !topics.is_empty() && newest.len() >= topics.len() {
            break;
        }
    }
    Ok(newest)
}

/// Every record of a segment's last `max_chunks` complete chunks, in file order (the logger
/// closes a chunk at each flush, 1 s): what a supervisor resuming a run reads of it (the time
/// base in its predecessor's health, fusion's newest state) without reading a long segment
/// whole. A killed logger's unfinished last chunk is not among them (see [`newest_samples`]).
pub fn tail_records(path: &Path, max_chunks: usize) -> Result<Vec<LogRecord>, String> {
    let mut index = ChunkIndex::read(path)?;
    // Channel id → (topic, type name); schemas and channels are in the header section or at
    // the start of the first chunk.
    let mut schemas = std::mem::take(&mut index.schemas);
    let mut channels: BTreeMap<u16, (Arc<str>, Arc<str>)> = BTreeMap::new();
    for (id, (topic, schema_id)) in &index.header_channels {
        let type_name = schemas.get(schema_id).cloned().unwrap_or(Arc::from(""));
        channels.insert(*id, (Arc::from(topic.as_str()), type_name));
    }
    let mut out: Vec<LogRecord> = Vec::new();
    let chunks = std::mem::take(&mut index.chunks);
    let n_chunks = chunks.len();
    let first_tail = n_chunks.saturating_sub(max_chunks.max(1));
    for (k, &(at, n)) in chunks.iter().enumerate() {
        if k != 0 && k < first_tail {
            continue;
        }
        let body = index.body(at, n)?;
        let Ok(Record::Chunk { header, data }) =
            mcap::parse_record(mcap::records::op::CHUNK, &body)
        else {
            continue;
        };
        let Ok(reader) = mcap::read::ChunkReader::new(header, &data) else {
            continue;
        };
        for rec in reader {
            match rec {
                Ok(Record::Schema { header, .. }) => {
                    schemas
                        .entry(header.id)
                        .or_insert(Arc::from(header.name.as_str()));
                }
                Ok(Record::Channel(c)) => {
                    let type_name = schemas.get(&c.schema_id).cloned().unwrap_or(Arc::from(""));
                    channels
                        .entry(c.id)
                        .or_insert((Arc::from(c.topic.as_str()), type_name));
                }
                Ok(Record::Message { header, data }) if k >= first_tail => {
                    let Some((service, type_name)) = channels.get(&header.channel_id) else {
                        continue;
                    };
                    out.push(LogRecord {
                        service: service.clone(),
                        type_name: type_name.clone(),
                        log_time_ns: header.log_time,
                        publish_time_ns: header.publish_time,
                        sequence: header.sequence,
                        bytes: data.into_owned(),
                    });
                }
                Ok(_) => {}
                Err(_) => break,
            }
        }
    }
    Ok(out)
}

/// Where a segment's complete chunks are, found by walking its top-level records by their
/// length prefixes (seeking over their bodies); a partial record at the end (a killed logger's
/// open chunk) ends the walk, as do the summary section and the footer.
struct ChunkIndex {
    file: std::fs::File,
    path: PathBuf,
    /// (offset of the body, body length) of every complete chunk.
    chunks: Vec<(u64, u64)>,
    /// Channel id → topic, of the channels outside chunks.
    topics: BTreeMap<u16, String>,
    /// Channel id → (topic, schema id), of the channels outside chunks.
    header_channels: BTreeMap<u16, (String, u16)>,
    /// Schema id → type name, of the schemas outside chunks.
    schemas: BTreeMap<u16, Arc<str>>,
    /// The first `agriloc.run` metadata record.
    run_metadata: Option<BTreeMap<String, String>>,
}

impl ChunkIndex {
    fn read(path: &Path) -> Result<Self, String> {
        Self::walk(path, false)
    }

    /// `until_run_metadata`: stop at the run metadata record (all [`run_metadata_of`] needs).
    fn walk(path: &Path, until_run_metadata: bool) -> Result<Self, String> {
        use mcap::records::op;
        use std::io::{Read, SeekFrom};
        let err = |e: std::io::Error| format!("{}: {e}", path.display());
        let mut f = std::fs::File::open(path).map_err(err)?;
        let len = f.metadata().map_err(err)?.len();
        let mut magic = [0u8; 8];
        if f.read_exact(&mut magic).is_err() || magic != MCAP_MAGIC {
            return Err(format!("{}: not an MCAP file", path.display()));
        }
        let mut index = Self {
            file: f,
            path: path.to_path_buf(),
            chunks: Vec::new(),
            topics: BTreeMap::new(),
            header_channels: BTreeMap::new(),
            schemas: BTreeMap::new(),
            run_metadata: None,
        };
        let mut pos = 8u64;
        loop {
            let mut head = [0u8; 9];
            index.file.seek(SeekFrom::Start(pos)).map_err(err)?;
            if index.file.read_exact(&mut head).is_err() {
                break;
            }
            let op_code = head[0];
            let n = u64::from_le_bytes(head[1..9].try_into().unwrap_or([0; 8]));
            let body_at = pos + 9;
            let Some(end) = body_at.checked_add(n).filter(|e| *e <= len) else {
                break; // the record runs past the end: a killed logger's unfinished chunk
            };
            match op_code {
                op::CHUNK => index.chunks.push((body_at, n)),
                op::CHANNEL | op::SCHEMA => {
                    let body = index.body(body_at, n)?;
                    match mcap::parse_record(op_code, &body) {
                        Ok(Record::Channel(c)) => {
                            index
                                .header_channels
                                .entry(c.id)
                                .or_insert((c.topic.clone(), c.schema_id));
                            index.topics.entry(c.id).or_insert(c.topic);
                        }
                        Ok(Record::Schema { header, .. }) => {
                            index
                                .schemas
                                .entry(header.id)
                                .or_insert(Arc::from(header.name.as_str()));
                        }
                        _ => {}
                    }
                }
                op::METADATA if index.run_metadata.is_none() => {
                    let body = index.body(body_at, n)?;
                    if let Ok(Record::Metadata(m)) = mcap::parse_record(op_code, &body)
                        && m.name == METADATA_RUN
                    {
                        index.run_metadata = Some(m.metadata);
                        if until_run_metadata {
                            break;
                        }
                    }
                }
                op::FOOTER | op::DATA_END => break,
                _ => {}
            }
            pos = end;
        }
        Ok(index)
    }

    fn body(&mut self, at: u64, n: u64) -> Result<Vec<u8>, String> {
        use std::io::{Read, SeekFrom};
        let err = |e: std::io::Error| format!("{}: {e}", self.path.display());
        let mut body = vec![0u8; usize::try_from(n).map_err(|_| "record too large".to_owned())?];
        self.file.seek(SeekFrom::Start(at)).map_err(err)?;
        self.file.read_exact(&mut body).map_err(err)?;
        Ok(body)
    }
}

/// (channel id, producer pid, seq) of every message of one chunk record's body, in order; the
/// channel records it holds go into `topics`. A damaged chunk yields what precedes the damage.
fn chunk_messages(body: &[u8], topics: &mut BTreeMap<u16, String>) -> Vec<(u16, u32, u64)> {
    let mut out = Vec::new();
    let Ok(Record::Chunk { header, data }) = mcap::parse_record(mcap::records::op::CHUNK, body)
    else {
        return out;
    };
    let Ok(reader) = mcap::read::ChunkReader::new(header, &data) else {
        return out;
    };
    for rec in reader {
        match rec {
            Ok(Record::Channel(c)) => {
                topics.entry(c.id).or_insert(c.topic);
            }
            Ok(Record::Message { header, data }) => {
                if let Some(h) = header_of(&data) {
                    out.push((header.channel_id, h.producer_pid, h.seq));
                }
            }
            Ok(_) => {}
            Err(_) => break,
        }
    }
    out
}

/// One segment of a run as read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SegmentInfo {
    pub index: u32,
    pub path: PathBuf,
    pub run_id: String,
    /// Records in the file.
    pub records: u64,
    /// Records also in an earlier segment (a restarted logger receives each service's last
    /// sample again: history 1), left out of the merged run.
    pub duplicates: u64,
    /// The file was finished by its logger (summary and footer written).
    pub finished: bool,
    /// Why reading stopped early (a killed logger's last, unclosed chunk), if it did.
    pub damage: Option<String>,
}

/// A run read from all its segments: one [`LogReader`] holding every record once, in segment
/// order, and what each segment contributed.
#[derive(Debug, Clone, Default)]
pub struct RunLog {
    pub log: LogReader,
    pub segments: Vec<SegmentInfo>,
}

/// Reads the run that `path` (any of its segments) belongs to: every segment of the same base
/// path with the same `run_id` as `path`, each read up to its first damaged record (a logger
/// killed with SIGKILL leaves every closed chunk readable), merged into one log with the
/// samples an earlier segment holds already left out.
pub fn read_run(path: impl AsRef<Path>) -> Result<RunLog, String> {
    let path = path.as_ref();
    let run_id = |m: Option<&BTreeMap<String, String>>| {
        m.and_then(|m| m.get("run_id")).cloned().unwrap_or_default()
    };
    let (first, first_damage) = read_log_recover(path)?;
    let wanted = run_id(first.metadata(METADATA_RUN));
    let mut out = RunLog::default();
    let mut seen: std::collections::BTreeSet<(Arc<str>, u32, u64, u64)> = Default::default();
    let mut channel_of: BTreeMap<Arc<str>, u16> = BTreeMap::new();
    let segments = if wanted.is_empty() {
        // A log from before segments: only the file itself.
        vec![(segment_of(path).1, path.to_path_buf())]
    } else {
        existing_segments(path)
    };
    for (index, seg_path) in segments {
        let (log, damage) = if seg_path == path {
            (first.clone(), first_damage.clone())
        } else {
            read_log_recover(&seg_path)?
        };
        let id = run_id(log.metadata(METADATA_RUN));
        if id != wanted {
            continue;
        }
        let mut info = SegmentInfo {
            index,
            path: seg_path.clone(),
            run_id: id,
            records: log.records.len() as u64,
            duplicates: 0,
            finished: is_finished(&seg_path).unwrap_or(false),
            damage,
        };
        for c in log.channels.values() {
            if !channel_of.contains_key(&c.service) {
                let id = out.log.channels.len() as u16;
                channel_of.insert(c.service.clone(), id);
                out.log.channels.insert(id, c.clone());
            }
        }
        for r in log.records {
            if let Some(h) = header_of(&r.bytes) {
                let key = (r.service.clone(), h.producer_pid, h.seq, h.t_pub_ns);
                if !seen.insert(key) {
                    info.duplicates += 1;
                    continue;
                }
            }
            out.log.records.push(r);
        }
        out.log.metadata.extend(log.metadata);
        out.segments.push(info);
    }
    Ok(out)
}

/// Writes `log` as a complete MCAP file (schemas, channels, every metadata record, every record
/// in order, summary and footer) plus an `agriloc.recovered` metadata record naming `source`
/// and why its reading stopped: `mcap recover` for a segment a killed logger left unfinished.
pub fn write_recovered<W: Write + Seek>(
    log: &LogReader,
    sink: W,
    source: &str,
    damage: Option<&str>,
) -> Result<W, String> {
    let mut mcap = WriteOptions::new()
        .profile(PROFILE)
        .library(format!(
            "agriloc-log-recover/{} {}",
            env!("CARGO_PKG_VERSION"),
            mcap::LIBRARY_IDENTIFIER
        ))
        .compression(Some(Compression::Zstd))
        .compression_threads(0)
        .create(sink)
        .map_err(|e| format!("MCAP header: {e}"))?;
    let mut channel_of: BTreeMap<Arc<str>, u16> = BTreeMap::new();
    for c in log.channels.values() {
        let schema = mcap
            .add_schema(&c.type_name, &c.schema_encoding, &c.schema)
            .map_err(|e| format!("MCAP schema {}: {e}", c.type_name))?;
        let id = mcap
            .add_channel(schema, &c.service, &c.message_encoding, &c.metadata)
            .map_err(|e| format!("MCAP channel {}: {e}", c.service))?;
        channel_of.insert(c.service.clone(), id);
    }
    for (name, metadata) in &log.metadata {
        mcap.write_metadata(&Metadata {
            name: name.clone(),
            metadata: metadata.clone(),
        })
        .map_err(|e| format!("MCAP metadata: {e}"))?;
    }
    for r in &log.records {
        let channel_id = *channel_of
            .get(&r.service)
            .ok_or_else(|| format!("record on {} has no channel", r.service))?;
        mcap.write_to_known_channel(
            &MessageHeader {
                channel_id,
                sequence: r.sequence,
                log_time: r.log_time_ns,
                publish_time: r.publish_time_ns,
            },
            &r.bytes,
        )
        .map_err(|e| format!("MCAP write: {e}"))?;
    }
    mcap.write_metadata(&Metadata {
        name: "agriloc.recovered".to_owned(),
        metadata: BTreeMap::from([
            ("source".to_owned(), source.to_owned()),
            ("records".to_owned(), log.records.len().to_string()),
            (
                "stopped_at".to_owned(),
                damage.unwrap_or("end of file").to_owned(),
            ),
        ]),
    })
    .map_err(|e| format!("MCAP metadata: {e}"))?;
    mcap.finish().map_err(|e| format!("MCAP finish: {e}"))?;
    Ok(mcap.into_inner())
}

impl RunLog {
    /// Segment by segment, then the merged run's [`LogReader::describe`].
    pub fn describe(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{} segment(s), {} records after removing duplicates",
            self.segments.len(),
            self.log.records.len()
        );
        for g in &self.segments {
            let _ = writeln!(
                s,
                "  segment {} {}: {} records ({} already in an earlier segment), {}{}",
                g.index,
                g.path.display(),
                g.records,
                g.duplicates,
                if g.finished {
                    "finished"
                } else {
                    "unfinished (logger killed): read up to its last closed chunk"
                },
                g.damage
                    .as_ref()
                    .map(|d| format!("; stopped at: {d}"))
                    .unwrap_or_default()
            );
        }
        s.push_str(&self.log.describe());
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::{
        Backend, FlowSample, FusedPose, FusionState, GnssFix, GroundTruth, Health, MagSample,
        WheelOdom,
    };
    use std::io::Cursor;

    /// A sample whose every byte is "random" (so a byte lost or moved shows), with a valid header.
    fn scrambled<T: Message>(seed: u64) -> T {
        let mut bytes = vec![0u8; size_of::<T>()];
        let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        for b in bytes.iter_mut() {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            *b = x as u8;
        }
        let mut t = T::from_bytes(&bytes).unwrap();
        let h = t.header_mut();
        h.seq = seed;
        h.t_pub_ns = 1_000 + seed;
        h.backend = Backend::Sim as u8;
        t
    }

    /// (service index, log time, bytes) of every message written.
    type Written = Vec<(usize, u64, Vec<u8>)>;

    fn write_all(compression: LogCompression) -> (Vec<u8>, Written) {
        let services = logged_services();
        let mut w = LogWriter::new(
            Cursor::new(Vec::new()),
            compression,
            "t-ns",
            &services,
            &BTreeMap::from([("scenario".to_owned(), "demo".to_owned())]),
        )
        .unwrap();
        let mut expected = Vec::new();
        let mut put = |w: &mut LogWriter<Cursor<Vec<u8>>>, svc: usize, seq: u64, b: &[u8]| {
            let log_time = 5_000_000 + expected.len() as u64;
            w.write(svc, log_time, 1_000 + seq, seq, b).unwrap();
            expected.push((svc, log_time, b.to_vec()));
        };
        for seq in 0..20u64 {
            put(&mut w, 0, seq, scrambled::<GnssFix>(seq).as_bytes());
            put(&mut w, 1, seq, scrambled::<FlowSample>(seq).as_bytes());
            put(&mut w, 2, seq, scrambled::<MagSample>(seq).as_bytes());
            put(&mut w, 3, seq, scrambled::<WheelOdom>(seq).as_bytes());
            put(&mut w, 4, seq, scrambled::<FusedPose>(seq).as_bytes());
            put(&mut w, 5, seq, scrambled::<GroundTruth>(seq).as_bytes());
            put(&mut w, 6, seq, scrambled::<FusionState>(seq).as_bytes());
            put(
                &mut w,
                7 + (seq as usize % 10),
                seq,
                scrambled::<Health>(seq).as_bytes(),
            );
            if seq == 10 {
                w.flush().unwrap();
            }
        }
        // seq beyond 32 bits
        put(
            &mut w,
            0,
            (7u64 << 32) + 3,
            scrambled::<GnssFix>((7u64 << 32) + 3).as_bytes(),
        );
        let out = w
            .finish(BTreeMap::from([(
                "sensor/gnss.samples".to_owned(),
                "21".to_owned(),
            )]))
            .unwrap()
            .into_inner();
        (out, expected)
    }

    #[test]
    fn every_message_type_round_trips_byte_exact() {
        for compression in [
            LogCompression::Zstd,
            LogCompression::Lz4,
            LogCompression::None,
        ] {
            let (file, expected) = write_all(compression);
            let log = LogReader::from_bytes(&file).unwrap();
            let services = logged_services();
            assert_eq!(log.records.len(), expected.len(), "{compression:?}");
            for (r, (svc, log_time, bytes)) in log.records.iter().zip(&expected) {
                assert_eq!(&*r.service, services[*svc].path);
                assert_eq!(&*r.type_name, services[*svc].type_name);
                assert_eq!(r.log_time_ns, *log_time);
                assert_eq!(&r.bytes, bytes, "{} not byte-exact", r.service);
            }
            // Every record has its type back.
            for (r, (svc, _, _)) in log.records.iter().zip(&expected) {
                let t = r.typed().unwrap();
                let ok = match (svc, &t) {
                    (0, LoggedSample::Gnss(_)) | (1, LoggedSample::Flow(_)) => true,
                    (2, LoggedSample::Mag(_)) | (3, LoggedSample::Odom(_)) => true,
                    (4, LoggedSample::Pose(_)) | (5, LoggedSample::Truth(_)) => true,
                    (6, LoggedSample::State(_)) => true,
                    (i, LoggedSample::Health(role, _)) => Role::ALL[*i - 7] == *role,
                    _ => false,
                };
                assert!(ok, "{} decoded as {t:?}", r.service);
            }
            // Typed access, with the header fields mapped to the MCAP message header.
            let poses = log.samples(&POSE).unwrap();
            assert_eq!(poses.len(), 20);
            assert_eq!(poses[7], scrambled::<FusedPose>(7));
            let gnss: Vec<&LogRecord> = log.records_of("sensor/gnss").collect();
            assert_eq!(gnss[3].sequence, 3);
            assert_eq!(gnss[3].publish_time_ns, 1_003);
            assert_eq!(gnss[20].sequence, 3, "low 32 bits of a 64-bit seq");
            assert_eq!(
                gnss[20].decode::<GnssFix>().unwrap().header.seq,
                (7u64 << 32) + 3
            );
            assert!(gnss[0].decode::<FusedPose>().is_none(), "type is checked");
            let h = log.samples(&health(Role::Fusion)).unwrap();
            assert_eq!(h.len(), 2); // seq 5 and 15
            assert_eq!(h[1], scrambled::<Health>(15));
            // Metadata and channel description.
            let run = log.metadata(METADATA_RUN).unwrap();
            assert_eq!(run["namespace"], "t-ns");
            assert_eq!(run["scenario"], "demo");
            assert_eq!(run["agriloc_version"], env!("CARGO_PKG_VERSION"));
            assert!(run["start_time_utc"].ends_with('Z'));
            assert_eq!(
                log.metadata(METADATA_SUMMARY).unwrap()["sensor/gnss.samples"],
                "21"
            );
            assert_eq!(log.channels.len(), 17);
            let pose_ch = log
                .channels
                .values()
                .find(|c| &*c.service == "fusion/pose")
                .unwrap();
            assert_eq!(pose_ch.message_encoding, MESSAGE_ENCODING);
            assert_eq!(pose_ch.metadata["service"], "t-ns/fusion/pose");
            assert_eq!(pose_ch.metadata["size_bytes"], "480");
            assert_eq!(&*pose_ch.type_name, "agriloc::FusedPose/v3");
            assert_eq!(pose_ch.schema_encoding, SCHEMA_ENCODING);
            let layout: serde_json::Value = serde_json::from_slice(&pose_ch.schema).unwrap();
            assert_eq!(layout["size"], 480);
            assert_eq!(layout["type_name"], "agriloc::FusedPose/v3");
        }
    }

    #[test]
    fn a_wrong_type_is_named_and_a_truncated_file_is_recovered() {
        let (file, expected) = write_all(LogCompression::Zstd);
        let log = LogReader::from_bytes(&file).unwrap();
        // Forge a record on the pose topic with GNSS bytes: decoding names the culprit.
        let mut forged = log.clone();
        forged.records[4].bytes.truncate(208);
        let e = forged.samples(&POSE).unwrap_err();
        assert!(e.contains("record 4 on fusion/pose"), "{e}");

        // Cut the file in the middle of its second chunk: strict reading fails, recovery returns
        // the first chunk (flushed at seq 10) intact.
        let cut = &file[..file.len() * 3 / 4];
        let e = LogReader::from_bytes(cut).unwrap_err();
        assert!(!e.is_empty());
        let (part, why) = LogReader::parse(cut, true);
        assert!(why.is_some());
        assert!(part.records.len() >= 11 * 8, "{}", part.records.len());
        for (r, (_, _, bytes)) in part.records.iter().zip(&expected) {
            assert_eq!(&r.bytes, bytes);
        }
        assert!(LogReader::from_bytes(b"not mcap").is_err());
    }

    #[test]
    fn service_info_recounts_gaps_from_the_bytes() {
        let services = logged_services();
        let mut w = LogWriter::new(
            Cursor::new(Vec::new()),
            LogCompression::Zstd,
            "t",
            &services,
            &BTreeMap::new(),
        )
        .unwrap();
        for seq in [0u64, 1, 2, 5, 6, 9] {
            let mut f = scrambled::<FlowSample>(seq);
            f.header_mut().producer_pid = 7;
            w.write(1, 1_000_000_000 + seq * 4_000_000, 0, seq, f.as_bytes())
                .unwrap();
        }
        let log = LogReader::from_bytes(&w.finish(BTreeMap::new()).unwrap().into_inner()).unwrap();
        let info = log.service_info();
        assert_eq!(info.len(), 17);
        let flow = info.iter().find(|i| &*i.service == "sensor/flow").unwrap();
        assert_eq!((flow.records, flow.gaps, flow.publishers_seen), (6, 4, 1));
        assert_eq!(flow.last_log_time_ns - flow.first_log_time_ns, 36_000_000);
        let text = log.describe();
        assert!(text.contains("sensor/flow"), "{text}");
        assert!(text.contains("agriloc::FlowSample/v1"), "{text}");
        let h = header_of(scrambled::<GnssFix>(99).as_bytes()).unwrap();
        assert_eq!(h, scrambled::<GnssFix>(99).header);
        assert!(header_of(&[0u8; 31]).is_none());
    }

    #[test]
    fn segments_are_numbered_created_exclusively_and_merged_without_duplicates() {
        let base = Path::new("/d/run.mcap");
        assert_eq!(segment_path(base, 0), base);
        assert_eq!(segment_path(base, 3), Path::new("/d/run.3.mcap"));
        assert_eq!(segment_of(Path::new("/d/run.3.mcap")), (base.into(), 3));
        assert_eq!(segment_of(base), (base.into(), 0));
        // Not segment numbers: 0, leading zeros, a name that is only digits.
        for p in ["/d/run.0.mcap", "/d/run.03.mcap", "/d/7.mcap"] {
            assert_eq!(segment_of(Path::new(p)), (PathBuf::from(p), 0), "{p}");
        }

        let dir = std::env::temp_dir().join(format!("agriloc-seg-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let base = dir.join("run.mcap");
        std::fs::write(&base, b"precious").unwrap();
        // An existing file is never opened for writing: the next free number is taken.
        let seg = create_segment(&base).unwrap();
        assert_eq!((seg.index, seg.path.clone()), (1, dir.join("run.1.mcap")));
        assert_eq!(std::fs::read(&base).unwrap(), b"precious");
        drop(seg);
        std::fs::remove_file(&base).unwrap();

        // Two segments of one run with the history sample repeated at the start of the second,
        // and a third segment of another run: read as one run of two segments.
        let write_seg = |k: u32, run: &str, seqs: std::ops::Range<u64>| {
            let services = logged_services();
            let meta = BTreeMap::from([("run_id".to_owned(), run.to_owned())]);
            let mut w = LogWriter::new(
                Cursor::new(Vec::new()),
                LogCompression::Zstd,
                "t",
                &services,
                &meta,
            )
            .unwrap();
            for seq in seqs {
                let mut f = scrambled::<FlowSample>(seq);
                f.header_mut().producer_pid = 7;
                w.write(1, seq, 0, seq, f.as_bytes()).unwrap();
            }
            let bytes = w.finish(BTreeMap::new()).unwrap().into_inner();
            std::fs::write(segment_path(&base, k), bytes).unwrap();
        };
        write_seg(0, "a", 0..10);
        write_seg(1, "a", 9..20);
        write_seg(2, "b", 0..5);
        let run = read_run(dir.join("run.1.mcap")).unwrap();
        assert_eq!(run.segments.len(), 2, "{}", run.describe());
        assert_eq!(run.segments[1].duplicates, 1);
        let seqs: Vec<u64> = run
            .log
            .samples(&FLOW)
            .unwrap()
            .iter()
            .map(|f| f.header.seq)
            .collect();
        assert_eq!(seqs, (0..20).collect::<Vec<_>>());
        assert!(run.segments.iter().all(|g| g.finished));
        assert_eq!(
            read_run(dir.join("run.2.mcap")).unwrap().log.records.len(),
            5
        );

        // A recovered copy of a cut file reads strictly and holds what recovery read.
        let (bytes, _) = write_all(LogCompression::Zstd);
        let cut = &bytes[..bytes.len() * 3 / 4];
        let (part, why) = LogReader::parse(cut, true);
        let fixed = write_recovered(&part, Cursor::new(Vec::new()), "cut", why.as_deref())
            .unwrap()
            .into_inner();
        let back = LogReader::from_bytes(&fixed).unwrap();
        assert_eq!(back.records, part.records);
        assert_eq!(back.metadata("agriloc.recovered").unwrap()["source"], "cut");
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn junk_path(dir: &Path) -> PathBuf {
        let junk = dir.join("junk.mcap");
        std::fs::write(&junk, b"not mcap at all").unwrap();
        junk
    }

    #[test]
    fn newest_samples_and_tail_records_read_the_tail_of_a_killed_loggers_segment() {
        let dir = std::env::temp_dir().join(format!("agriloc-newest-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let services = logged_services();
        let path = dir.join("run.mcap");
        let mut w = LogWriter::new(
            std::io::BufWriter::new(std::fs::File::create(&path).unwrap()),
            LogCompression::Zstd,
            "t",
            &services,
            &BTreeMap::new(),
        )
        .unwrap();
        // Flow (service 1) from pid 7, then from pid 8 (a restarted producer); truth (5) in
        // the first chunks only; 30 chunks, one flush each.
        for k in 0..30u64 {
            for i in 0..10 {
                let seq = k * 10 + i;
                let mut f = scrambled::<FlowSample>(seq);
                f.header_mut().producer_pid = if k < 20 { 7 } else { 8 };
                f.header_mut().seq = if k < 20 { seq } else { seq - 200 };
                w.write(1, seq, 0, seq, f.as_bytes()).unwrap();
                if k < 3 {
                    let mut t = scrambled::<GroundTruth>(seq);
                    t.header_mut().producer_pid = 9;
                    t.header_mut().seq = seq;
                    w.write(5, seq, 0, seq, t.as_bytes()).unwrap();
                }
            }
            w.flush().unwrap();
        }
        // SIGKILL: a sample in the open chunk never reaches the file (the writer is not
        // finished), and the file ends in a partly written chunk record.
        let mut f = scrambled::<FlowSample>(999);
        f.header_mut().producer_pid = 8;
        f.header_mut().seq = 999;
        w.write(1, 999, 0, 999, f.as_bytes()).unwrap();
        std::mem::forget(w);
        {
            use std::io::Write as _;
            let mut file = std::fs::OpenOptions::new()
                .append(true)
                .open(&path)
                .unwrap();
            file.write_all(&[mcap::records::op::CHUNK]).unwrap();
            file.write_all(&1000u64.to_le_bytes()).unwrap();
            file.write_all(&[0u8; 100]).unwrap();
        }

        let newest = newest_samples(&path, 4).unwrap();
        assert_eq!(newest.get(FLOW.path).copied(), Some((8, 99)), "{newest:?}");
        // Truth is only in the first chunks: beyond the 4 read from the end, not found.
        assert_eq!(newest.get(TRUTH.path), None, "{newest:?}");
        let all = newest_samples(&path, 64).unwrap();
        assert_eq!(all.get(TRUTH.path).copied(), Some((9, 29)), "{all:?}");
        assert_eq!(all.len(), 2, "{all:?}");
        // The last two closed chunks, typed: 20 flow samples of pid 8, the last seq 99.
        let tail = tail_records(&path, 2).unwrap();
        assert_eq!(tail.len(), 20, "{} records", tail.len());
        let flows: Vec<FlowSample> = tail.iter().filter_map(|r| r.decode()).collect();
        assert_eq!(flows.len(), 20);
        assert!(flows.iter().all(|f| f.header.producer_pid == 8));
        assert_eq!(flows.last().map(|f| f.header.seq), Some(99));
        assert!(tail_records(&junk_path(&dir), 2).is_err());

        // Not an MCAP file: an error, no panic.
        assert!(newest_samples(&junk_path(&dir), 4).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn utc_formatting() {
        assert_eq!(utc_rfc3339(0), "1970-01-01T00:00:00.000Z");
        // 2024-02-29T12:34:56.789Z
        assert_eq!(
            utc_rfc3339(1_709_210_096_789_000_000),
            "2024-02-29T12:34:56.789Z"
        );
    }
}
