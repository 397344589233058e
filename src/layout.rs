//! `agriloc layout [SERVICE] [--python | --c-header]`: what a client in another language needs
//! to read a service — the type's byte layout (the same description the MCAP logger writes as
//! its schema, from `offset_of!` on the real types), the pinned type name, and the QoS of the
//! publish-subscribe service and its companion event service, exactly as `shm_types::Ipc`
//! opens them. Generated from the code on every call, so a layout change (a new `/vN`) reaches
//! every client without anyone copying a struct by hand.

use agriloc_consumers::layout::{FieldType, Layout, message_layout, nested_layout, schema_json};
use agriloc_defs::status;
use serde_json::{Value, json};
use shm_types::service::{
    EV_PUBLISHER_DEAD, EV_PUBLISHER_DOWN, EV_PUBLISHER_UP, EV_SAMPLE, EVENT_EXTRA_LISTENERS,
    EVENT_ID_MAX, EVENT_MAX_NOTIFIERS, FLOW, GNSS, MAG, ODOM, POSE, Qos, ServiceSpec, TRUTH,
    health,
};
use shm_types::{Message, Role};

#[derive(Debug, Clone, clap::Args)]
pub struct LayoutArgs {
    /// Service path (fusion/pose, sensor/flow, health/fusion, …) or its type name.
    #[arg(default_value = "fusion/pose")]
    pub service: String,
    /// Print a Python module (ctypes structures, type name, QoS, flag constants).
    #[arg(long, conflicts_with = "c_header")]
    pub python: bool,
    /// Print a C/C++ header (structs with static size asserts, type name, QoS).
    #[arg(long)]
    pub c_header: bool,
}

/// A service and what opening it takes.
#[derive(Debug)]
struct Info {
    path: &'static str,
    type_name: &'static str,
    size: usize,
    qos: Qos,
}

fn info<T: Message>(spec: &ServiceSpec<T>) -> Info {
    Info {
        path: spec.path,
        type_name: T::TYPE_NAME,
        size: size_of::<T>(),
        qos: spec.qos,
    }
}

fn services() -> Vec<Info> {
    let mut v = vec![
        info(&POSE),
        info(&FLOW),
        info(&GNSS),
        info(&MAG),
        info(&ODOM),
        info(&TRUTH),
    ];
    v.extend(Role::ALL.iter().map(|r| info(&health(*r))));
    v
}

/// Named constants of the flag fields a type carries: every status bit and source state, from
/// their one definition (`agriloc_defs::status`).
fn constants(type_name: &str) -> Vec<(&'static str, &'static str, u64)> {
    if type_name != shm_types::FusedPose::TYPE_NAME {
        return Vec::new();
    }
    let g = "FusionStatus";
    let bits = status::FLAGS
        .iter()
        .map(|n| (g, n.name, u64::from(n.value)));
    let states = status::SOURCE_STATES
        .iter()
        .map(|n| (g, n.name, u64::from(n.value)));
    bits.chain(states).collect()
}

fn find(what: &str) -> Result<Info, String> {
    services()
        .into_iter()
        .find(|s| s.path == what || s.type_name == what)
        .ok_or_else(|| {
            let names: Vec<&str> = services().iter().map(|s| s.path).collect();
            format!(
                "unknown service or type {what:?}; known: {}",
                names.join(", ")
            )
        })
}

/// The settings `shm_types::Ipc` opens the service pair with.
fn qos_json(s: &Info) -> Value {
    let q = s.qos;
    json!({
        "publish_subscribe": {
            "history_size": q.history,
            "subscriber_max_buffer_size": q.max_buffer,
            "subscriber_max_borrowed_samples": q.max_borrowed,
            "enable_safe_overflow": true,
            "max_publishers": q.max_publishers,
            "max_subscribers": q.max_subscribers,
            "max_nodes": q.max_nodes,
        },
        "event": {
            "max_notifiers": EVENT_MAX_NOTIFIERS,
            "max_listeners": q.max_subscribers + EVENT_EXTRA_LISTENERS,
            "max_nodes": q.max_nodes,
            "event_id_max_value": EVENT_ID_MAX,
            "notifier_created_event": EV_PUBLISHER_UP,
            "notifier_dropped_event": EV_PUBLISHER_DOWN,
            "notifier_dead_event": EV_PUBLISHER_DEAD,
            "sample_event": EV_SAMPLE,
        },
    })
}

/// Structs in definition order: every nested struct after the ones it uses.
fn ordered(top: &Layout) -> Vec<Layout> {
    fn visit(l: Layout, out: &mut Vec<Layout>) {
        for f in &l.fields {
            if let FieldType::Struct(n, _) = f.ty
                && !out.iter().any(|o| o.name == n)
                && let Some(nl) = nested_layout(n)
            {
                visit(nl, out);
            }
        }
        if !out.iter().any(|o| o.name == l.name) {
            out.push(l);
        }
    }
    let mut out = Vec::new();
    visit(top.clone(), &mut out);
    out
}

fn py_type(t: FieldType) -> String {
    match t {
        FieldType::U8 => "ctypes.c_uint8".into(),
        FieldType::I16 => "ctypes.c_int16".into(),
        FieldType::U16 => "ctypes.c_uint16".into(),
        FieldType::U32 => "ctypes.c_uint32".into(),
        FieldType::I32 => "ctypes.c_int32".into(),
        FieldType::U64 => "ctypes.c_uint64".into(),
        FieldType::I64 => "ctypes.c_int64".into(),
        FieldType::F64 => "ctypes.c_double".into(),
        FieldType::Struct(n, _) => n.into(),
    }
}

fn c_type(t: FieldType) -> String {
    match t {
        FieldType::U8 => "uint8_t".into(),
        FieldType::I16 => "int16_t".into(),
        FieldType::U16 => "uint16_t".into(),
        FieldType::U32 => "uint32_t".into(),
        FieldType::I32 => "int32_t".into(),
        FieldType::U64 => "uint64_t".into(),
        FieldType::I64 => "int64_t".into(),
        FieldType::F64 => "double".into(),
        FieldType::Struct(n, _) => format!("agriloc_{n}"),
    }
}

fn python(s: &Info, top: &Layout) -> String {
    let mut o = String::new();
    o += &format!(
        "# Generated by `agriloc layout {} --python` from shm-types (agriloc {}).\n\
         # Do not edit: regenerate (the agriloc_client package does so at import).\n\
         import ctypes\n\n",
        s.path,
        env!("CARGO_PKG_VERSION")
    );
    for l in ordered(top) {
        o += &format!("\nclass {}(ctypes.Structure):\n    _fields_ = [\n", l.name);
        for f in &l.fields {
            let t = py_type(f.ty);
            let t = if f.count > 1 {
                format!("{t} * {}", f.count)
            } else {
                t
            };
            o += &format!("        (\"{}\", {t}),  # offset {}\n", f.name, f.offset);
        }
        o += "    ]\n";
        if l.name == top.name {
            o += &format!(
                "\n    @staticmethod\n    def type_name() -> str:\n        \
                 \"\"\"The pinned iceoryx2 type name (the payload's identity).\"\"\"\n        \
                 return \"{}\"\n",
                s.type_name
            );
        }
        o += &format!(
            "\nassert ctypes.sizeof({0}) == {1}, \"{0}: layout differs from shm-types\"\n",
            l.name, l.size
        );
        for f in &l.fields {
            o += &format!("assert {}.{}.offset == {}\n", l.name, f.name, f.offset);
        }
    }
    o += &format!(
        "\nassert ctypes.alignment({}) == 8\n\nPAYLOAD = {}\nTYPE_NAME = \"{}\"\nSERVICE_PATH = \"{}\"\n",
        top.name, top.name, s.type_name, s.path
    );
    let q = qos_json(s);
    o += &format!("PUBLISH_SUBSCRIBE = {}\n", py_dict(&q["publish_subscribe"]));
    o += &format!("EVENT = {}\n", py_dict(&q["event"]));
    let consts = constants(s.type_name);
    let mut groups: Vec<&str> = consts.iter().map(|c| c.0).collect();
    groups.dedup();
    for g in groups {
        o += &format!("\n\nclass {g}Flags:\n");
        for (_, n, v) in consts.iter().filter(|c| c.0 == g) {
            o += &format!("    {n} = {v}\n");
        }
    }
    o
}

fn py_dict(v: &Value) -> String {
    let items: Vec<String> = v
        .as_object()
        .map(|m| {
            m.iter()
                .map(|(k, v)| {
                    let v = match v {
                        Value::Bool(true) => "True".to_owned(),
                        Value::Bool(false) => "False".to_owned(),
                        v => v.to_string(),
                    };
                    format!("\"{k}\": {v}")
                })
                .collect()
        })
        .unwrap_or_default();
    format!("{{{}}}", items.join(", "))
}

fn c_header(s: &Info, top: &Layout) -> String {
    let guard = format!("AGRILOC_{}_H", top.name.to_ascii_uppercase());
    let mut o = format!(
        "/* Generated by `agriloc layout {} --c-header` from shm-types (agriloc {}).\n \
         * Do not edit: regenerate. #[repr(C)], no padding, 8-byte aligned, host byte order. */\n\
         #ifndef {guard}\n#define {guard}\n\n#include <stdint.h>\n",
        s.path,
        env!("CARGO_PKG_VERSION")
    );
    for l in ordered(top) {
        o += &format!("\ntypedef struct agriloc_{0} {{\n", l.name);
        for f in &l.fields {
            let arr = if f.count > 1 {
                format!("[{}]", f.count)
            } else {
                String::new()
            };
            o += &format!(
                "    {} {}{arr}; /* offset {} */\n",
                c_type(f.ty),
                f.name,
                f.offset
            );
        }
        if l.name == top.name {
            o += &format!(
                "#ifdef __cplusplus\n    /* iceoryx2 C++ bindings read the type name from here. */\n    \
                 static constexpr const char* IOX2_TYPE_NAME = \"{}\";\n#endif\n",
                s.type_name
            );
        }
        o += &format!("}} agriloc_{};\n", l.name);
        o += &format!(
            "#ifdef __cplusplus\nstatic_assert(sizeof(agriloc_{0}) == {1}, \"agriloc_{0} layout\");\n\
             #else\n_Static_assert(sizeof(agriloc_{0}) == {1}, \"agriloc_{0} layout\");\n#endif\n",
            l.name, l.size
        );
    }
    let up = top.name.to_ascii_uppercase();
    let q = s.qos;
    o += &format!(
        "\n#define AGRILOC_{up}_TYPE_NAME \"{}\"\n#define AGRILOC_{up}_SERVICE_PATH \"{}\" /* below the namespace: \"<ns>/{}\" */\n\
         /* publish-subscribe QoS (set every one explicitly, as agriloc does) */\n\
         #define AGRILOC_{up}_HISTORY_SIZE {}\n#define AGRILOC_{up}_SUBSCRIBER_MAX_BUFFER_SIZE {}\n\
         #define AGRILOC_{up}_SUBSCRIBER_MAX_BORROWED_SAMPLES {}\n#define AGRILOC_{up}_ENABLE_SAFE_OVERFLOW 1\n\
         #define AGRILOC_{up}_MAX_PUBLISHERS {}\n#define AGRILOC_{up}_MAX_SUBSCRIBERS {}\n#define AGRILOC_{up}_MAX_NODES {}\n\
         /* companion event service of the same name */\n\
         #define AGRILOC_{up}_EVENT_MAX_NOTIFIERS {}\n#define AGRILOC_{up}_EVENT_MAX_LISTENERS {}\n\
         #define AGRILOC_{up}_EVENT_ID_MAX_VALUE {}\n#define AGRILOC_EV_SAMPLE {}\n#define AGRILOC_EV_PUBLISHER_UP {}\n\
         #define AGRILOC_EV_PUBLISHER_DOWN {}\n#define AGRILOC_EV_PUBLISHER_DEAD {}\n",
        s.type_name,
        s.path,
        s.path,
        q.history,
        q.max_buffer,
        q.max_borrowed,
        q.max_publishers,
        q.max_subscribers,
        q.max_nodes,
        EVENT_MAX_NOTIFIERS,
        q.max_subscribers + EVENT_EXTRA_LISTENERS,
        EVENT_ID_MAX,
        EV_SAMPLE,
        EV_PUBLISHER_UP,
        EV_PUBLISHER_DOWN,
        EV_PUBLISHER_DEAD
    );
    for (g, n, v) in constants(s.type_name) {
        o += &format!("#define AGRILOC_{}_{n} {v}u\n", g.to_ascii_uppercase());
    }
    o += &format!("\n#endif /* {guard} */\n");
    o
}

pub fn run(a: &LayoutArgs) -> Result<(), String> {
    let s = find(&a.service)?;
    let top = message_layout(s.type_name)
        .ok_or_else(|| format!("{}: no layout description", s.type_name))?;
    if top.size != s.size {
        return Err(format!(
            "{}: layout description has {} bytes, the type {}",
            s.type_name, top.size, s.size
        ));
    }
    if a.python {
        print!("{}", python(&s, &top));
    } else if a.c_header {
        print!("{}", c_header(&s, &top));
    } else {
        let schema: Value = schema_json(s.type_name)
            .and_then(|t| serde_json::from_str(&t).ok())
            .ok_or("no schema")?;
        let consts: serde_json::Map<String, Value> = constants(s.type_name)
            .into_iter()
            .map(|(g, n, v)| (format!("{g}.{n}"), json!(v)))
            .collect();
        let v = json!({
            "service_path": s.path,
            "type_name": s.type_name,
            "size": s.size,
            "alignment": 8,
            "qos": qos_json(&s),
            "layout": schema,
            "constants": consts,
        });
        println!(
            "{}",
            serde_json::to_string_pretty(&v).map_err(|e| e.to_string())?
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::FusionStatus;

    #[test]
    fn every_service_has_a_layout_that_tiles_and_an_ordered_definition() {
        for s in services() {
            let top = message_layout(s.type_name).unwrap();
            assert_eq!(top.size, s.size, "{}", s.type_name);
            let order = ordered(&top);
            // Each struct is defined after every struct it uses.
            for (i, l) in order.iter().enumerate() {
                for f in &l.fields {
                    if let FieldType::Struct(n, _) = f.ty {
                        let j = order.iter().position(|o| o.name == n).unwrap();
                        assert!(j < i, "{} uses {n} before it is defined", l.name);
                    }
                }
            }
            assert_eq!(order.last().unwrap().name, top.name);
        }
    }

    #[test]
    fn every_status_bit_and_source_state_is_a_named_constant() {
        let consts = constants(shm_types::FusedPose::TYPE_NAME);
        assert_eq!(
            consts.len(),
            status::FLAGS.len() + status::SOURCE_STATES.len()
        );
        let named = |n: &str| consts.iter().find(|c| c.1 == n).map(|c| c.2);
        // Each bit of the wire type, by value: none left out.
        for b in 0..32 {
            let bit = 1u32 << b;
            if let Some(n) = status::flag(bit) {
                assert_eq!(named(n.name), Some(u64::from(bit)), "{}", n.name);
            }
        }
        assert_eq!(
            named("MODE_WARM_START"),
            Some(u64::from(FusionStatus::MODE_WARM_START))
        );
        assert_eq!(
            named("SOURCE_ISOLATED"),
            Some(u64::from(FusionStatus::SOURCE_ISOLATED))
        );
        assert!(constants(shm_types::FlowSample::TYPE_NAME).is_empty());
    }

    #[test]
    fn generated_python_and_c_carry_the_pinned_name_sizes_and_qos() {
        let s = find("fusion/pose").unwrap();
        let top = message_layout(s.type_name).unwrap();
        let py = python(&s, &top);
        assert!(py.contains(&format!("return \"{}\"", shm_types::FusedPose::TYPE_NAME)));
        assert!(py.contains(&format!(
            "assert ctypes.sizeof(FusedPose) == {}",
            size_of::<shm_types::FusedPose>()
        )));
        assert!(py.contains(&format!(
            "\"subscriber_max_buffer_size\": {}",
            shm_types::service::POSE.qos.max_buffer
        )));
        assert!(py.contains(&format!(
            "MODE_OUTPUT_VALID = {}",
            FusionStatus::MODE_OUTPUT_VALID
        )));
        for name in ["MODE_WARM_START", "SOURCE_ISOLATED"] {
            assert!(py.contains(&format!("    {name} = ")), "{name}");
        }
        let h = c_header(&s, &top);
        assert!(h.contains("static constexpr const char* IOX2_TYPE_NAME"));
        assert!(h.contains(&format!(
            "_Static_assert(sizeof(agriloc_FusedPose) == {}",
            size_of::<shm_types::FusedPose>()
        )));
        assert!(find("nope/x").unwrap_err().contains("fusion/pose"));
        assert_eq!(
            find(shm_types::FlowSample::TYPE_NAME).unwrap().path,
            "sensor/flow"
        );
    }
}
