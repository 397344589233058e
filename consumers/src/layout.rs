//! Byte layouts of the shared-memory types, written into the MCAP schema records so that a log
//! can be decoded without agriloc's source (e.g. a numpy structured dtype in Python).
//!
//! Offsets come from `core::mem::offset_of!` on the real types, so they cannot drift; the test
//! `layouts_tile_every_type_exactly` checks that each type's listed fields cover its bytes
//! without holes or overlaps — a field added to `shm-types` without being listed here fails it.

use core::mem::offset_of;

use serde_json::{Value, json};
use shm_types::msg::{Counter, LatencyStats, Name24, SampleHeader, ServiceStats};
use shm_types::{
    FlowSample, FusedPose, FusionState, FusionStatus, GnssFix, GroundTruth, Health, MagSample,
    Message, WheelOdom,
};

/// The type of one field (its elements, for an array).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldType {
    U8,
    I16,
    U16,
    U32,
    I32,
    U64,
    I64,
    F64,
    /// A nested struct, by name (see [`Layout::nested`]).
    Struct(&'static str, usize),
}

impl FieldType {
    pub fn size(self) -> usize {
        match self {
            Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::U32 | Self::I32 => 4,
            Self::U64 | Self::I64 | Self::F64 => 8,
            Self::Struct(_, n) => n,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::U8 => "u8",
            Self::I16 => "i16",
            Self::U16 => "u16",
            Self::U32 => "u32",
            Self::I32 => "i32",
            Self::U64 => "u64",
            Self::I64 => "i64",
            Self::F64 => "f64",
            Self::Struct(n, _) => n,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field {
    pub name: &'static str,
    pub offset: usize,
    pub ty: FieldType,
    /// Array length (1 for a scalar).
    pub count: usize,
}

/// One struct's layout.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    pub name: &'static str,
    pub size: usize,
    pub fields: Vec<Field>,
}

macro_rules! ty {
    (u8) => {
        FieldType::U8
    };
    (i16) => {
        FieldType::I16
    };
    (u16) => {
        FieldType::U16
    };
    (u32) => {
        FieldType::U32
    };
    (i32) => {
        FieldType::I32
    };
    (u64) => {
        FieldType::U64
    };
    (i64) => {
        FieldType::I64
    };
    (f64) => {
        FieldType::F64
    };
    ($s:ident) => {
        FieldType::Struct(stringify!($s), size_of::<$s>())
    };
}

macro_rules! count {
    () => {
        1
    };
    ($n:literal) => {
        $n
    };
}

/// `layout!(T; field: type, array: type[N], nested: Struct, ...)`
macro_rules! layout {
    ($t:ident; $($f:ident : $ty:ident $([$n:literal])?),* $(,)?) => {
        Layout {
            name: stringify!($t),
            size: size_of::<$t>(),
            fields: vec![$(Field {
                name: stringify!($f),
                offset: offset_of!($t, $f),
                ty: ty!($ty),
                count: count!($($n)?),
            }),*],
        }
    };
}

fn sample_header() -> Layout {
    layout!(SampleHeader; seq: u64, t_meas_ns: u64, t_pub_ns: u64, producer_pid: u32,
        backend: u8, source: u8, _reserved: u8[2])
}
fn fusion_status() -> Layout {
    layout!(FusionStatus; flags: u32, cov_resets: u32, source_state: u8[4], rtk_state: u8,
        _reserved: u8[3], pos_resets: u32, steps_clamped: u32, rejected: u32[4], invalid: u32[4],
        late: u32[4], fused: u32[4], last_reset_delta: f64[3])
}
fn name24() -> Layout {
    layout!(Name24; bytes: u8[24])
}
fn counter() -> Layout {
    layout!(Counter; name: Name24, value: i64)
}
fn latency_stats() -> Layout {
    layout!(LatencyStats; name: Name24, count: u64, min_ns: u64, p50_ns: u64, p90_ns: u64,
        p99_ns: u64, p999_ns: u64, max_ns: u64)
}
fn service_stats() -> Layout {
    layout!(ServiceStats; name: Name24, samples: u64, gaps: u64, publishers_seen: u64,
        last_age_ns: u64, rate_mhz: u64)
}

/// The layout of a message type, by its pinned type name.
pub fn message_layout(type_name: &str) -> Option<Layout> {
    Some(match type_name {
        GnssFix::TYPE_NAME => layout!(GnssFix; header: SampleHeader, itow_ms: u32, fix_type: u8,
            carr_soln: u8, num_sv: u8, enu_origin: u8, flags: u32, relpos_carr_soln: u8,
            _reserved: u8[3], lat_deg: f64, lon_deg: f64, height_m: f64, hmsl_m: f64,
            enu_m: f64[3], vel_ned_mps: f64[3], relpos_ned_m: f64[3], relpos_acc_ned_m: f64[3],
            h_acc_m: f64, v_acc_m: f64, s_acc_mps: f64, p_dop: f64),
        FlowSample::TYPE_NAME => layout!(FlowSample; header: SampleHeader, integration_us: u32,
            sonar_age_us: u32, frame_count: u16, quality: u8, flags: u8, _reserved: u32,
            flow_integral_rad: f64[2], gyro_integral_rad: f64[3], ground_distance_m: f64,
            gyro_temperature_c: f64, velocity_body_mps: f64[2], yaw_rate_rps: f64),
        MagSample::TYPE_NAME => layout!(MagSample; header: SampleHeader, raw_counts: i16[3],
            flags: u8, _reserved: u8, gain_lsb_per_gauss: u32, _reserved2: u32,
            field_body_gauss: f64[3], field_calibrated: f64[3], heading_mag_rad: f64,
            field_norm: f64),
        WheelOdom::TYPE_NAME => layout!(WheelOdom; header: SampleHeader, edges_total: u64,
            missed_edges: u64, interval_ns: u64, event: u8, flags: u8, _reserved: u8[2],
            line_seqno: u32, distance_m: f64, speed_mps: f64, metres_per_edge: f64),
        FusedPose::TYPE_NAME => layout!(FusedPose; header: SampleHeader, x_m: f64, y_m: f64,
            heading_rad: f64, speed_mps: f64, yaw_rate_rps: f64, cov: f64[25],
            t_horizon_ns: u64, t_trigger_meas_ns: u64, t_trigger_recv_ns: u64,
            watermark_ns: u64[4], t_last_abs_fix_ns: u64, status: FusionStatus, hpl_m: f64,
            integrity_risk: f64, inputs_received: u32[4]),
        FusionState::TYPE_NAME => layout!(FusionState; header: SampleHeader, x: f64[9],
            p: f64[81], t_consumed_ns: u64, t_last_abs_fix_ns: u64, first_input_ns: u64[4],
            config_hash: u64, generation: u32, flags: u32, origin_pid: u32,
            layout_version: u32, origin_seq: u64, dr_dist_m: f64, t_dr_ns: u64,
            unresolved_m: f64, t_unresolved_ns: u64),
        GroundTruth::TYPE_NAME => layout!(GroundTruth; header: SampleHeader, x_m: f64, y_m: f64,
            heading_rad: f64, speed_mps: f64, yaw_rate_rps: f64, distance_m: f64,
            row_index: i32, segment: u32),
        Health::TYPE_NAME => layout!(Health; header: SampleHeader, role: u8, state: u8,
            backend: u8, n_counters: u8, n_latencies: u8, n_services: u8, _reserved: u8[2],
            pid: u32, _reserved2: u32, uptime_ns: u64, message: u8[128], counters: Counter[64],
            latencies: LatencyStats[12], services: ServiceStats[16]),
        _ => return None,
    })
}

/// The layout of a nested struct, by name.
pub fn nested_layout(name: &str) -> Option<Layout> {
    Some(match name {
        "SampleHeader" => sample_header(),
        "FusionStatus" => fusion_status(),
        "Name24" => name24(),
        "Counter" => counter(),
        "LatencyStats" => latency_stats(),
        "ServiceStats" => service_stats(),
        _ => return None,
    })
}

impl Layout {
    /// Every nested struct this layout uses, transitively, each once, in first-use order.
    pub fn nested(&self) -> Vec<Layout> {
        let mut out: Vec<Layout> = Vec::new();
        let mut todo: Vec<&'static str> = self
            .fields
            .iter()
            .filter_map(|f| match f.ty {
                FieldType::Struct(n, _) => Some(n),
                _ => None,
            })
            .collect();
        while let Some(n) = todo.first().copied() {
            todo.remove(0);
            if out.iter().any(|l| l.name == n) {
                continue;
            }
            if let Some(l) = nested_layout(n) {
                todo.extend(l.fields.iter().filter_map(|f| match f.ty {
                    FieldType::Struct(n, _) => Some(n),
                    _ => None,
                }));
                out.push(l);
            }
        }
        out
    }

    /// Checks that the fields tile the struct: contiguous, in order, ending at its size.
    pub fn check(&self) -> Result<(), String> {
        let mut fields = self.fields.clone();
        fields.sort_by_key(|f| f.offset);
        let mut end = 0;
        for f in &fields {
            if f.offset != end {
                return Err(format!(
                    "{}.{} starts at {} but the previous field ends at {end}",
                    self.name, f.name, f.offset
                ));
            }
            end = f.offset + f.ty.size() * f.count;
        }
        if end != self.size {
            return Err(format!(
                "{}: fields end at {end}, the type has {} bytes (a field is not listed)",
                self.name, self.size
            ));
        }
        Ok(())
    }

    fn fields_json(&self) -> Value {
        Value::Array(
            self.fields
                .iter()
                .map(|f| {
                    json!({"name": f.name, "offset": f.offset, "type": f.ty.name(), "count": f.count})
                })
                .collect(),
        )
    }
}

/// The schema-record text of a message type: its layout and those of the structs it nests, as
/// JSON. Byte order is the writer's (see the `endianness` run metadata).
pub fn schema_json(type_name: &str) -> Option<String> {
    let l = message_layout(type_name)?;
    let nested: serde_json::Map<String, Value> = l
        .nested()
        .iter()
        .map(|n| {
            (
                n.name.to_owned(),
                json!({"size": n.size, "fields": n.fields_json()}),
            )
        })
        .collect();
    let v = json!({
        "type_name": type_name,
        "struct": l.name,
        "encoding": crate::logfile::MESSAGE_ENCODING,
        "repr": "C, no padding, 8-byte aligned",
        "size": l.size,
        "fields": l.fields_json(),
        "structs": nested,
        "source": "shm-types/src/msg.rs",
    });
    serde_json::to_string_pretty(&v).ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::logfile::logged_services;

    #[test]
    fn layouts_tile_every_type_exactly() {
        for s in logged_services() {
            let l = message_layout(s.type_name).unwrap();
            assert_eq!(l.size, s.size_bytes);
            l.check().unwrap();
            for n in l.nested() {
                n.check().unwrap();
            }
        }
        let health = message_layout(Health::TYPE_NAME).unwrap();
        let names: Vec<&str> = health.nested().iter().map(|l| l.name).collect();
        assert_eq!(
            names,
            [
                "SampleHeader",
                "Counter",
                "LatencyStats",
                "ServiceStats",
                "Name24"
            ]
        );
    }

    #[test]
    fn a_missing_field_is_detected() {
        let mut l = message_layout(FusedPose::TYPE_NAME).unwrap();
        l.fields.retain(|f| f.name != "t_horizon_ns");
        let e = l.check().unwrap_err();
        assert!(e.contains("t_trigger_meas_ns starts at"), "{e}");
        let mut l = message_layout(GroundTruth::TYPE_NAME).unwrap();
        l.fields.pop();
        assert!(l.check().unwrap_err().contains("a field is not listed"));
    }

    #[test]
    fn schema_json_decodes_a_field() {
        // Read x_m of a pose through the published layout, as a foreign tool would.
        let text = schema_json(FusedPose::TYPE_NAME).unwrap();
        let v: Value = serde_json::from_str(&text).unwrap();
        let x = v["fields"]
            .as_array()
            .unwrap()
            .iter()
            .find(|f| f["name"] == "x_m")
            .unwrap();
        assert_eq!(x["type"], "f64");
        let off = x["offset"].as_u64().unwrap() as usize;
        let mut p = FusedPose::zeroed();
        p.x_m = 12.625;
        let b = p.as_bytes();
        assert_eq!(
            f64::from_ne_bytes(b[off..off + 8].try_into().unwrap()),
            12.625
        );
        assert_eq!(v["structs"]["FusionStatus"]["size"], 112);
        assert!(schema_json("agriloc::Nope/v1").is_none());
    }
}
