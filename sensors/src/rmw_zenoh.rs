//! rmw_zenoh's wire conventions (ROS 2 over Zenoh without a ROS install): the key
//! expression of a topic, the liveliness tokens that make a node and its endpoints show in
//! `ros2 node list` and `ros2 topic list`, the compact QoS string inside them, the
//! attachment of every sample, and the type hashes that Jazzy and later put in the keys.
//! docs/ROS2.md ("The bridge's wire format") says where each comes from.
//!
//! Written here rather than taken from a crate: the Rust crates that implement rmw_zenoh
//! (ros-z and others) are whole ROS client libraries; the bridge needs only these strings
//! and 33 bytes of attachment.

use std::fmt::Write as _;

use sha2::{Digest, Sha256};
use thiserror::Error;

/// The hermetic prefix of every liveliness token (a `*` never matches it).
pub const ADMIN_SPACE: &str = "@ros2_lv";

/// Which ROS 2 distribution's keys to speak: Humble's carry no type hash, Jazzy's and
/// later ones' (Kilted, Rolling) carry the type's RIHS01 hash.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Distro {
    Humble,
    Jazzy,
}

impl Distro {
    pub fn type_hash(self, ty: &RosType) -> &'static str {
        match self {
            Distro::Humble => "TypeHashNotSupported",
            Distro::Jazzy => ty.rihs01,
        }
    }
}

/// A message type the bridge speaks, with its hash (REP 2011's RIHS01).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RosType {
    /// As rosbag2 and `ros2 topic list -t` name it: `geometry_msgs/msg/PoseArray`.
    pub name: &'static str,
    pub rihs01: &'static str,
}

impl RosType {
    /// The name as DDS declares it, which rmw_zenoh puts in keys:
    /// `geometry_msgs::msg::dds_::PoseArray_`.
    pub fn dds_name(&self) -> String {
        let mut parts = self.name.rsplitn(2, '/');
        let (base, package) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
        format!("{}::dds_::{base}_", package.replace('/', "::"))
    }
}

/// The hashes as `tools/ros2/type_hashes.py` computes them with rosbags from the message
/// definitions Jazzy ships (vision_msgs 4.1.1's for Detection2DArray); the ROS 2 tests run
/// the script and compare.
pub const POSE_ARRAY: RosType = RosType {
    name: "geometry_msgs/msg/PoseArray",
    rihs01: "RIHS01_af0cc36d190e104d546d168d6b39df04fa4b4ccecf59cb4c9ed328d3d5004aa0",
};
pub const POSE_STAMPED: RosType = RosType {
    name: "geometry_msgs/msg/PoseStamped",
    rihs01: "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
};
pub const ODOMETRY: RosType = RosType {
    name: "nav_msgs/msg/Odometry",
    rihs01: "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
};
pub const IMAGE: RosType = RosType {
    name: "sensor_msgs/msg/Image",
    rihs01: "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
};
pub const DIAGNOSTIC_ARRAY: RosType = RosType {
    name: "diagnostic_msgs/msg/DiagnosticArray",
    rihs01: "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
};
pub const DETECTION_2D_ARRAY: RosType = RosType {
    name: "vision_msgs/msg/Detection2DArray",
    rihs01: "RIHS01_214274120007f4a683866481336b70310268cfa107aebe9d594a6acf75bda968",
};

/// Every type of the table above.
pub const TYPES: &[RosType] = &[
    POSE_ARRAY,
    POSE_STAMPED,
    ODOMETRY,
    IMAGE,
    DIAGNOSTIC_ARRAY,
    DETECTION_2D_ARRAY,
];

#[derive(Debug, Error, PartialEq)]
pub enum NameError {
    #[error("`{0}` is not a ROS 2 name: it must start with `/` (a fully qualified name)")]
    NotAbsolute(String),
    #[error(
        "`{0}` is not a ROS 2 name: only letters, digits, `_` and `/` between non-empty tokens, none starting with a digit"
    )]
    Invalid(String),
    #[error("`{0}` is not a ROS 2 node name: letters, digits and `_`, not starting with a digit")]
    Node(String),
}

fn valid_token(t: &str) -> bool {
    !t.is_empty()
        && !t.starts_with(|c: char| c.is_ascii_digit())
        && t.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// Checks a fully qualified topic name or namespace (`/` alone is the root namespace), as
/// rcl's name rules have it (design article "Topic and Service name mapping").
pub fn check_name(name: &str) -> Result<(), NameError> {
    let Some(rest) = name.strip_prefix('/') else {
        return Err(NameError::NotAbsolute(name.into()));
    };
    if rest.is_empty() || rest.split('/').all(valid_token) {
        Ok(())
    } else {
        Err(NameError::Invalid(name.into()))
    }
}

pub fn check_node_name(name: &str) -> Result<(), NameError> {
    if valid_token(name) {
        Ok(())
    } else {
        Err(NameError::Node(name.into()))
    }
}

/// A name with its `/` replaced by `%` (an empty one is `%`), so that it is one chunk.
pub fn mangle(name: &str) -> String {
    if name.is_empty() {
        "%".into()
    } else {
        name.replace('/', "%")
    }
}

/// A topic's key: `<domain>/<name without its leading slash>/<DDS type>/<hash>`.
pub fn topic_key(domain: u32, topic: &str, ty: &RosType, distro: Distro) -> String {
    format!(
        "{domain}/{}/{}/{}",
        topic.trim_matches('/'),
        ty.dds_name(),
        distro.type_hash(ty)
    )
}

/// The QoS an endpoint declares, in the three policies the bridge sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    pub reliable: bool,
    pub transient_local: bool,
    /// KEEP_LAST's depth.
    pub depth: u32,
}

impl Qos {
    /// rmw_zenoh's compact form `reliability:durability:history,depth:deadline_s,ns:
    /// lifespan_s,ns:liveliness,lease_s,lease_ns`, each field empty where it equals
    /// rmw_zenoh's default (RELIABLE, VOLATILE, KEEP_LAST 42, infinite durations, AUTOMATIC).
    /// The numbers are rmw's enum values: BEST_EFFORT 2, TRANSIENT_LOCAL 1.
    pub fn keyexpr(&self) -> String {
        let reliability = if self.reliable { "" } else { "2" };
        let durability = if self.transient_local { "1" } else { "" };
        let depth = if self.depth == 42 {
            String::new()
        } else {
            self.depth.to_string()
        };
        format!("{reliability}:{durability}:,{depth}:,:,:,,")
    }
}

/// The ROS 2 node the bridge appears as.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeIdentity {
    pub domain: u32,
    /// The Zenoh session's id, as Zenoh prints it (lowercase hex).
    pub zid: String,
    pub namespace: String,
    pub name: String,
}

/// What an endpoint is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EntityKind {
    Publisher,
    Subscription,
}

impl EntityKind {
    fn code(self) -> &'static str {
        match self {
            EntityKind::Publisher => "MP",
            EntityKind::Subscription => "MS",
        }
    }
}

/// The node's id within its session: the bridge's session holds one node.
const NODE_ID: u32 = 0;

impl NodeIdentity {
    /// `@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<name>`; the
    /// enclave (SROS) is unset (`%`).
    pub fn node_token(&self) -> String {
        format!(
            "{ADMIN_SPACE}/{}/{}/{NODE_ID}/{NODE_ID}/NN/%/{}/{}",
            self.domain,
            self.zid,
            mangle(self.namespace.trim_end_matches('/')),
            self.name
        )
    }

    /// An endpoint's token: the node's fields, the endpoint's id and kind, then the
    /// topic (mangled), its DDS type, its hash and its QoS.
    pub fn endpoint_token(
        &self,
        entity_id: u32,
        kind: EntityKind,
        topic: &str,
        ty: &RosType,
        distro: Distro,
        qos: Qos,
    ) -> String {
        let mut s = format!(
            "{ADMIN_SPACE}/{}/{}/{NODE_ID}/{entity_id}/{}/%/{}/{}",
            self.domain,
            self.zid,
            kind.code(),
            mangle(self.namespace.trim_end_matches('/')),
            self.name
        );
        let _ = write!(
            s,
            "/{}/{}/{}/{}",
            mangle(topic),
            ty.dds_name(),
            distro.type_hash(ty),
            qos.keyexpr()
        );
        s
    }
}

/// An endpoint's global id: 16 bytes that no other endpoint has. rmw_zenoh takes them from
/// a 128-bit hash of the endpoint's liveliness token; the first half of its SHA-256 does
/// the same here (only uniqueness matters to a receiver).
pub fn gid(token: &str) -> [u8; 16] {
    let digest = Sha256::digest(token.as_bytes());
    let mut out = [0; 16];
    out.copy_from_slice(&digest[..16]);
    out
}

/// What rmw_zenoh attaches to every sample: 8 bytes of sequence number and 8 of source
/// time (ns since the epoch), both little-endian i64, then the length of the GID in one
/// byte (16) and the GID: Zenoh's own serialization of `(i64, i64, [u8; 16])`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attachment {
    pub sequence_number: i64,
    pub source_timestamp_ns: i64,
    pub gid: [u8; 16],
}

/// 8 + 8 + 1 + 16 bytes.
pub const ATTACHMENT_LEN: usize = 33;

#[derive(Debug, Error, PartialEq)]
pub enum AttachmentError {
    #[error(
        "an attachment of {0} bytes is not rmw_zenoh's ({ATTACHMENT_LEN}: i64, i64, 16-byte GID)"
    )]
    Length(usize),
    #[error("the attachment's GID is declared {0} bytes long, not 16")]
    GidLength(u8),
}

impl Attachment {
    pub fn encode(&self) -> [u8; ATTACHMENT_LEN] {
        let mut out = [0; ATTACHMENT_LEN];
        out[..8].copy_from_slice(&self.sequence_number.to_le_bytes());
        out[8..16].copy_from_slice(&self.source_timestamp_ns.to_le_bytes());
        out[16] = 16;
        out[17..].copy_from_slice(&self.gid);
        out
    }

    pub fn decode(bytes: &[u8]) -> Result<Self, AttachmentError> {
        let b: &[u8; ATTACHMENT_LEN] = bytes
            .try_into()
            .map_err(|_| AttachmentError::Length(bytes.len()))?;
        if b[16] != 16 {
            return Err(AttachmentError::GidLength(b[16]));
        }
        let i64_at = |at: usize| {
            let mut v = [0; 8];
            v.copy_from_slice(&b[at..at + 8]);
            i64::from_le_bytes(v)
        };
        let mut gid = [0; 16];
        gid.copy_from_slice(&b[17..]);
        Ok(Self {
            sequence_number: i64_at(0),
            source_timestamp_ns: i64_at(8),
            gid,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const STRING: RosType = RosType {
        name: "std_msgs/msg/String",
        rihs01: "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    };

    #[test]
    fn topic_keys_are_those_of_rmw_zenohs_design_document() {
        assert_eq!(
            topic_key(0, "/chatter", &STRING, Distro::Jazzy),
            "0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
        );
        assert_eq!(
            topic_key(0, "/robot1/chatter", &STRING, Distro::Humble),
            "0/robot1/chatter/std_msgs::msg::dds_::String_/TypeHashNotSupported"
        );
        assert_eq!(
            DETECTION_2D_ARRAY.dds_name(),
            "vision_msgs::msg::dds_::Detection2DArray_"
        );
    }

    #[test]
    fn tokens_are_those_of_rmw_zenohs_design_document() {
        // The design document's talker on domain 2: a publisher of depth 7, all else default.
        let talker = NodeIdentity {
            domain: 2,
            zid: "8b20917502ee955ac4476e0266340d5c".into(),
            namespace: "/".into(),
            name: "talker".into(),
        };
        let qos = Qos {
            reliable: true,
            transient_local: false,
            depth: 7,
        };
        assert_eq!(
            talker.endpoint_token(
                10,
                EntityKind::Publisher,
                "/chatter",
                &STRING,
                Distro::Jazzy,
                qos
            ),
            "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"
        );
        let listener = NodeIdentity {
            domain: 2,
            zid: "aac3178e146ba6f1fc6e6a4085e77f21".into(),
            namespace: "/".into(),
            name: "listener".into(),
        };
        assert_eq!(
            listener.node_token(),
            "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
        );
        let in_ns = NodeIdentity {
            namespace: "/drone1".into(),
            ..listener
        };
        let best_effort_latched = Qos {
            reliable: false,
            transient_local: true,
            depth: 1,
        };
        assert!(
            in_ns
                .endpoint_token(
                    3,
                    EntityKind::Subscription,
                    "/drone1/gates",
                    &POSE_ARRAY,
                    Distro::Humble,
                    best_effort_latched
                )
                .ends_with("/0/3/MS/%/%drone1/listener/%drone1%gates/geometry_msgs::msg::dds_::PoseArray_/TypeHashNotSupported/2:1:,1:,:,:,,")
        );
    }

    #[test]
    fn attachments_are_33_bytes_and_read_back() {
        let a = Attachment {
            sequence_number: 0x0102030405060708,
            source_timestamp_ns: 1_700_000_000_123_456_789,
            gid: gid("@ros2_lv/0/x"),
        };
        let bytes = a.encode();
        assert_eq!(bytes[..8], [8, 7, 6, 5, 4, 3, 2, 1]);
        assert_eq!(bytes[16], 16);
        assert_eq!(Attachment::decode(&bytes), Ok(a));
        assert_eq!(
            Attachment::decode(&bytes[..32]),
            Err(AttachmentError::Length(32))
        );
        let mut bad = bytes;
        bad[16] = 15;
        assert_eq!(
            Attachment::decode(&bad),
            Err(AttachmentError::GidLength(15))
        );
        assert_ne!(gid("@ros2_lv/0/x"), gid("@ros2_lv/0/y"));
    }

    #[test]
    fn names_follow_ros_2s_rules() {
        for good in ["/", "/gates", "/drone_1/gatelight/map"] {
            assert_eq!(check_name(good), Ok(()), "{good}");
        }
        for bad in ["gates", "/gates/", "//gates", "/1gates", "/ga-tes", "/a b"] {
            assert!(check_name(bad).is_err(), "{bad}");
        }
        assert!(check_node_name("gatelight").is_ok());
        assert!(check_node_name("gate/light").is_err());
        assert!(check_node_name("").is_err());
    }
}
