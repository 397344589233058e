//! Namespaces, roles (processes) and sources (streams), and the service names built from them.

use core::fmt;

/// Environment variable that carries the service-name prefix to every process.
pub const NAMESPACE_ENV: &str = "AGRILOC_NS";
/// Prefix used when neither `--ns` nor `AGRILOC_NS` is given.
pub const DEFAULT_NAMESPACE: &str = "agriloc";

/// A service-name prefix. Two pipelines on one machine (a bench replay beside the live robot, or
/// parallel tests) never share a service by accident as long as their namespaces differ.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Namespace(String);

impl Namespace {
    /// Validates a namespace: 1..=64 characters of `[A-Za-z0-9_.-]`.
    pub fn new(name: &str) -> Result<Self, String> {
        if name.is_empty() || name.len() > 64 {
            return Err(format!("namespace {name:?} must have 1 to 64 characters"));
        }
        if let Some(c) = name
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.')))
        {
            return Err(format!(
                "namespace {name:?} contains {c:?}; only letters, digits, '_', '-' and '.' are allowed"
            ));
        }
        Ok(Self(name.to_owned()))
    }

    /// `explicit` if given, else `$AGRILOC_NS`, else [`DEFAULT_NAMESPACE`].
    pub fn resolve(explicit: Option<&str>) -> Result<Self, String> {
        match explicit {
            Some(n) => Self::new(n),
            None => match std::env::var(NAMESPACE_ENV) {
                Ok(n) if !n.is_empty() => Self::new(&n),
                _ => Self::new(DEFAULT_NAMESPACE),
            },
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// Full iceoryx2 service name for a path such as `sensor/gnss`.
    pub fn service(&self, path: &str) -> String {
        format!("{}/{}", self.0, path)
    }
}

impl fmt::Display for Namespace {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// The stream a sample belongs to; stored in [`crate::SampleHeader::source`].
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Source {
    Gnss = 1,
    Flow = 2,
    Mag = 3,
    Odom = 4,
    Pose = 5,
    Truth = 6,
    Health = 7,
}

impl Source {
    /// The four sensors, in the fusion's tie-break order for equal measurement times.
    pub const SENSORS: [Source; 4] = [Source::Gnss, Source::Flow, Source::Mag, Source::Odom];

    pub fn from_u8(v: u8) -> Option<Self> {
        Some(match v {
            1 => Self::Gnss,
            2 => Self::Flow,
            3 => Self::Mag,
            4 => Self::Odom,
            5 => Self::Pose,
            6 => Self::Truth,
            7 => Self::Health,
            _ => return None,
        })
    }

    /// Index 0..4 for the four sensors (arrays in [`crate::FusedPose`] use it).
    pub fn sensor_index(self) -> Option<usize> {
        match self {
            Self::Gnss => Some(0),
            Self::Flow => Some(1),
            Self::Mag => Some(2),
            Self::Odom => Some(3),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Gnss => "gnss",
            Self::Flow => "flow",
            Self::Mag => "mag",
            Self::Odom => "odom",
            Self::Pose => "pose",
            Self::Truth => "truth",
            Self::Health => "health",
        }
    }

    pub fn parse_sensor(name: &str) -> Option<Self> {
        Self::SENSORS.into_iter().find(|s| s.name() == name)
    }
}

/// A process of the pipeline. Each publishes `health/<role>`.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Role {
    Gnss = 1,
    Flow = 2,
    Mag = 3,
    Odom = 4,
    Truth = 5,
    Fusion = 6,
    Guidance = 7,
    Logger = 8,
    Status = 9,
    Supervisor = 10,
}

impl Role {
    pub const ALL: [Role; 10] = [
        Role::Gnss,
        Role::Flow,
        Role::Mag,
        Role::Odom,
        Role::Truth,
        Role::Fusion,
        Role::Guidance,
        Role::Logger,
        Role::Status,
        Role::Supervisor,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::Gnss => "gnss",
            Self::Flow => "flow",
            Self::Mag => "mag",
            Self::Odom => "odom",
            Self::Truth => "truth",
            Self::Fusion => "fusion",
            Self::Guidance => "guidance",
            Self::Logger => "logger",
            Self::Status => "status",
            Self::Supervisor => "supervisor",
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|r| r.name() == name)
    }

    pub fn from_u8(v: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|r| *r as u8 == v)
    }

    /// The producer role of a sensor source.
    pub fn of_sensor(s: Source) -> Option<Self> {
        match s {
            Source::Gnss => Some(Self::Gnss),
            Source::Flow => Some(Self::Flow),
            Source::Mag => Some(Self::Mag),
            Source::Odom => Some(Self::Odom),
            _ => None,
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn namespace_rejects_bad_characters_with_the_culprit() {
        let e = Namespace::new("a/b").unwrap_err();
        assert!(e.contains("'/'"), "{e}");
        assert!(Namespace::new("").is_err());
        assert!(Namespace::new(&"x".repeat(65)).is_err());
        assert_eq!(
            Namespace::new("t-1.a_b").unwrap().service("sensor/gnss"),
            "t-1.a_b/sensor/gnss"
        );
    }

    #[test]
    fn roles_and_sources_round_trip() {
        for r in Role::ALL {
            assert_eq!(Role::parse(r.name()), Some(r));
            assert_eq!(Role::from_u8(r as u8), Some(r));
        }
        for s in Source::SENSORS {
            assert_eq!(Source::parse_sensor(s.name()), Some(s));
            assert_eq!(Source::from_u8(s as u8), Some(s));
        }
    }
}
