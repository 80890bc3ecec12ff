//! The ROS 2 messages gatelight reads and writes, in their CDR wire form (the payload of a
//! rosbag2 MCAP message and of an rmw_zenoh sample): images, poses, odometry, transforms
//! (docs/ROS2.md). The fields follow the message definitions of ROS 2's
//! `common_interfaces` (`sensor_msgs`, `geometry_msgs`, `nav_msgs`, `std_msgs`) and
//! `rcl_interfaces` (`builtin_interfaces`) in order, as CDR requires; `cdr-encoding`
//! (the CDR of RustDDS) does the encoding, this module the 4-byte encapsulation header
//! that ROS 2 puts in front of every payload.

use cdr_encoding::{CdrDeserializer, CdrSerializer};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize, de::DeserializeOwned};
use thiserror::Error;

use crate::track::{PoseSample, UNKNOWN_VARIANCE, Variance};

/// The encapsulation header of little-endian plain CDR (`CDR_LE`), as ROS 2 writes it.
pub const CDR_LE_HEADER: [u8; 4] = [0, 1, 0, 0];

#[derive(Debug, Error)]
pub enum CdrError {
    #[error("{0} bytes cannot hold a CDR payload (its 4-byte encapsulation header at least)")]
    Short(usize),
    #[error("encapsulation {0:#04x}{1:02x} is not plain CDR (0x0000 big-endian, 0x0001 little)")]
    Encapsulation(u8, u8),
    #[error("not a {type_name}: {source}")]
    Decode {
        type_name: &'static str,
        source: cdr_encoding::Error,
    },
    #[error("encoding a {type_name}: {source}")]
    Encode {
        type_name: &'static str,
        source: cdr_encoding::Error,
    },
}

/// A message of a known ROS 2 type.
pub trait RosMessage: Serialize + DeserializeOwned {
    /// The type as rosbag2 and rmw_zenoh name it, such as `sensor_msgs/msg/Image`.
    const TYPE_NAME: &'static str;
}

/// Decodes one CDR payload (encapsulation header first).
pub fn decode<T: RosMessage>(payload: &[u8]) -> Result<T, CdrError> {
    let [0, kind, _, _, body @ ..] = payload else {
        return match payload {
            [a, b, _, _, ..] => Err(CdrError::Encapsulation(*a, *b)),
            _ => Err(CdrError::Short(payload.len())),
        };
    };
    let err = |source| CdrError::Decode {
        type_name: T::TYPE_NAME,
        source,
    };
    match kind {
        0 => T::deserialize(&mut CdrDeserializer::<byteorder::BigEndian>::new(body)).map_err(err),
        1 => {
            T::deserialize(&mut CdrDeserializer::<byteorder::LittleEndian>::new(body)).map_err(err)
        }
        k => Err(CdrError::Encapsulation(0, *k)),
    }
}

/// Encodes `message` as little-endian CDR with its encapsulation header.
pub fn encode<T: RosMessage>(message: &T) -> Result<Vec<u8>, CdrError> {
    let mut out = CDR_LE_HEADER.to_vec();
    message
        .serialize(&mut CdrSerializer::<_, byteorder::LittleEndian>::new(
            &mut out,
        ))
        .map_err(|source| CdrError::Encode {
            type_name: T::TYPE_NAME,
            source,
        })?;
    Ok(out)
}

/// builtin_interfaces/msg/Time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// Nanoseconds since the epoch of the stamp's clock; none before it.
    pub fn to_ns(self) -> Option<u64> {
        u64::try_from(self.sec)
            .ok()
            .map(|s| s * 1_000_000_000 + u64::from(self.nanosec))
    }

    pub fn from_ns(t_ns: u64) -> Self {
        Self {
            sec: (t_ns / 1_000_000_000).min(i32::MAX as u64) as i32,
            nanosec: (t_ns % 1_000_000_000) as u32,
        }
    }
}

/// std_msgs/msg/Header.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// sensor_msgs/msg/Image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

impl RosMessage for Image {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/Image";
}

/// sensor_msgs/msg/CompressedImage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

impl RosMessage for CompressedImage {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/CompressedImage";
}

/// geometry_msgs/msg/Point and geometry_msgs/msg/Vector3 (the same three doubles).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// geometry_msgs/msg/Quaternion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RosQuaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

/// geometry_msgs/msg/Pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: RosQuaternion,
}

/// A row-major 6x6 covariance (float64[36]: x, y, z, roll, pitch, yaw).
pub type Covariance = [[f64; 6]; 6];

/// geometry_msgs/msg/PoseWithCovariance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    pub covariance: Covariance,
}

/// geometry_msgs/msg/Twist.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Point,
    pub angular: Point,
}

/// geometry_msgs/msg/TwistWithCovariance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    pub twist: Twist,
    pub covariance: Covariance,
}

/// geometry_msgs/msg/PoseStamped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

impl RosMessage for PoseStamped {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/PoseStamped";
}

/// geometry_msgs/msg/PoseWithCovarianceStamped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovarianceStamped {
    pub header: Header,
    pub pose: PoseWithCovariance,
}

impl RosMessage for PoseWithCovarianceStamped {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/PoseWithCovarianceStamped";
}

/// nav_msgs/msg/Odometry: the pose of `child_frame_id` in `header.frame_id`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}

impl RosMessage for Odometry {
    const TYPE_NAME: &'static str = "nav_msgs/msg/Odometry";
}

/// geometry_msgs/msg/Transform.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Point,
    pub rotation: RosQuaternion,
}

/// geometry_msgs/msg/TransformStamped: what motion-capture bridges such as vicon_bridge
/// publish per subject.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

impl RosMessage for TransformStamped {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/TransformStamped";
}

/// geometry_msgs/msg/PoseArray: the gate map as the bridge publishes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseArray {
    pub header: Header,
    pub poses: Vec<Pose>,
}

impl RosMessage for PoseArray {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/PoseArray";
}

/// vision_msgs/msg/Point2D (vision_msgs 4).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Point2D {
    pub x: f64,
    pub y: f64,
}

/// vision_msgs/msg/Pose2D (vision_msgs 4).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose2D {
    pub position: Point2D,
    pub theta: f64,
}

/// vision_msgs/msg/BoundingBox2D.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct BoundingBox2D {
    pub center: Pose2D,
    pub size_x: f64,
    pub size_y: f64,
}

/// vision_msgs/msg/ObjectHypothesis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectHypothesis {
    pub class_id: String,
    pub score: f64,
}

/// vision_msgs/msg/ObjectHypothesisWithPose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectHypothesisWithPose {
    pub hypothesis: ObjectHypothesis,
    pub pose: PoseWithCovariance,
}

/// vision_msgs/msg/Detection2D.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection2D {
    pub header: Header,
    pub results: Vec<ObjectHypothesisWithPose>,
    pub bbox: BoundingBox2D,
    pub id: String,
}

/// vision_msgs/msg/Detection2DArray: one frame's detections.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection2DArray {
    pub header: Header,
    pub detections: Vec<Detection2D>,
}

impl RosMessage for Detection2DArray {
    const TYPE_NAME: &'static str = "vision_msgs/msg/Detection2DArray";
}

/// diagnostic_msgs/msg/KeyValue.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeyValue {
    pub key: String,
    pub value: String,
}

/// diagnostic_msgs/msg/DiagnosticStatus; `level` is OK 0, WARN 1, ERROR 2, STALE 3.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<KeyValue>,
}

/// diagnostic_msgs/msg/DiagnosticArray.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}

impl RosMessage for DiagnosticArray {
    const TYPE_NAME: &'static str = "diagnostic_msgs/msg/DiagnosticArray";
}

/// The pose types a pose topic may carry.
pub const POSE_TYPES: &[&str] = &[
    Odometry::TYPE_NAME,
    PoseStamped::TYPE_NAME,
    PoseWithCovarianceStamped::TYPE_NAME,
    TransformStamped::TYPE_NAME,
];

/// The image types an image topic may carry.
pub const IMAGE_TYPES: &[&str] = &[Image::TYPE_NAME, CompressedImage::TYPE_NAME];

#[derive(Debug, Error, PartialEq)]
pub enum PoseMessageError {
    #[error("`{0}` is not a pose type gatelight reads (one of {types})", types = POSE_TYPES.join(", "))]
    UnknownType(String),
    #[error("stamp {0}.{1:09} s is before the clock's epoch")]
    Stamp(i32, u32),
    #[error("position or orientation is not finite")]
    NotFinite,
    #[error("orientation (x, y, z, w) has norm {0:.6}, not 1")]
    NotUnit(f64),
}

/// A pose message of type `type_name` (one of [`POSE_TYPES`]) as a pose sample at its
/// header stamp: ROS's pose of the body in the world is gatelight's (both REP 103: world
/// z up, body x forward, y left, z up). Quaternions within 1e-3 of unit are normalised.
pub fn pose_sample(type_name: &str, payload: &[u8]) -> Result<PoseSample, PoseDecodeError> {
    let (header, position, orientation, variance) = match type_name {
        Odometry::TYPE_NAME => {
            let m: Odometry = decode(payload)?;
            let p = m.pose.pose;
            (
                m.header,
                p.position,
                p.orientation,
                variance_of(&m.pose.covariance),
            )
        }
        PoseStamped::TYPE_NAME => {
            let m: PoseStamped = decode(payload)?;
            (
                m.header,
                m.pose.position,
                m.pose.orientation,
                UNKNOWN_VARIANCE,
            )
        }
        PoseWithCovarianceStamped::TYPE_NAME => {
            let m: PoseWithCovarianceStamped = decode(payload)?;
            let p = m.pose.pose;
            (
                m.header,
                p.position,
                p.orientation,
                variance_of(&m.pose.covariance),
            )
        }
        TransformStamped::TYPE_NAME => {
            let m: TransformStamped = decode(payload)?;
            let t = m.transform;
            (m.header, t.translation, t.rotation, UNKNOWN_VARIANCE)
        }
        other => return Err(PoseMessageError::UnknownType(other.to_string()).into()),
    };
    let t_ns = header.stamp.to_ns().ok_or(PoseMessageError::Stamp(
        header.stamp.sec,
        header.stamp.nanosec,
    ))?;
    let q = Quaternion::new(orientation.w, orientation.x, orientation.y, orientation.z);
    let v = Vector3::new(position.x, position.y, position.z);
    if !(v.iter().all(|x| x.is_finite()) && q.coords.iter().all(|x| x.is_finite())) {
        return Err(PoseMessageError::NotFinite.into());
    }
    let norm = q.norm();
    if (norm - 1.0).abs() > 1e-3 {
        return Err(PoseMessageError::NotUnit(norm).into());
    }
    // A quaternion unit to f64 precision is kept bit for bit.
    let rotation = if (norm - 1.0).abs() < 1e-12 {
        UnitQuaternion::new_unchecked(q)
    } else {
        UnitQuaternion::new_normalize(q)
    };
    Ok(PoseSample {
        t_ns,
        pose: Isometry3::from_parts(Translation3::from(v), rotation),
        variance,
    })
}

/// Why a pose payload gave no pose.
#[derive(Debug, Error)]
pub enum PoseDecodeError {
    #[error(transparent)]
    Cdr(#[from] CdrError),
    #[error(transparent)]
    Message(#[from] PoseMessageError),
}

/// The diagonal of a ROS covariance, NaN where it is unknown (ROS marks an unknown
/// covariance with -1 in its first element, and all zeros means none was given).
fn variance_of(c: &Covariance) -> Variance {
    if c[0][0] < 0.0 || c.iter().flatten().all(|v| *v == 0.0) {
        return UNKNOWN_VARIANCE;
    }
    std::array::from_fn(|i| c[i][i])
}

/// An image payload as 8-bit pixels: its header stamp, size and channels (1 or 3, RGB).
#[derive(Debug, Clone, PartialEq)]
pub struct Pixels {
    pub t_ns: u64,
    pub width: u32,
    pub height: u32,
    pub channels: u32,
    pub data: Vec<u8>,
}

#[derive(Debug, Error)]
pub enum ImageDecodeError {
    #[error(transparent)]
    Cdr(#[from] CdrError),
    #[error("`{0}` is not an image type gatelight reads (one of {types})", types = IMAGE_TYPES.join(", "))]
    UnknownType(String),
    #[error(
        "encoding `{0}` is not one gatelight reads (mono8, mono16, rgb8, rgb16, bgr8, bgr16, rgba8, bgra8)"
    )]
    Encoding(String),
    #[error("a {width}x{height} {encoding} image with step {step} needs {need} bytes, has {have}")]
    Size {
        width: u32,
        height: u32,
        encoding: String,
        step: u32,
        need: usize,
        have: usize,
    },
    #[error("stamp {0}.{1:09} s is before the clock's epoch")]
    Stamp(i32, u32),
    #[error("compressed image (format `{format}`) cannot be decoded: {detail}")]
    Compressed { format: String, detail: String },
}

/// Decodes an image message of `type_name` (one of [`IMAGE_TYPES`]): raw images of
/// 8-bit and 16-bit mono, RGB and BGR (16-bit scaled to 8 bits), and RGBA/BGRA (alpha
/// dropped); compressed JPEG and PNG.
pub fn image_pixels(type_name: &str, payload: &[u8]) -> Result<Pixels, ImageDecodeError> {
    match type_name {
        Image::TYPE_NAME => raw_pixels(decode(payload)?),
        CompressedImage::TYPE_NAME => compressed_pixels(decode(payload)?),
        other => Err(ImageDecodeError::UnknownType(other.to_string())),
    }
}

fn stamp_ns(h: &Header) -> Result<u64, ImageDecodeError> {
    h.stamp
        .to_ns()
        .ok_or(ImageDecodeError::Stamp(h.stamp.sec, h.stamp.nanosec))
}

fn raw_pixels(m: Image) -> Result<Pixels, ImageDecodeError> {
    let t_ns = stamp_ns(&m.header)?;
    // (channels in the message, bytes per channel, channel order to RGB, channels out)
    let (cin, depth, order, cout): (usize, usize, [usize; 3], u32) = match m.encoding.as_str() {
        "mono8" | "8UC1" => (1, 1, [0; 3], 1),
        "mono16" | "16UC1" => (1, 2, [0; 3], 1),
        "rgb8" => (3, 1, [0, 1, 2], 3),
        "bgr8" | "8UC3" => (3, 1, [2, 1, 0], 3),
        "rgb16" => (3, 2, [0, 1, 2], 3),
        "bgr16" | "16UC3" => (3, 2, [2, 1, 0], 3),
        "rgba8" => (4, 1, [0, 1, 2], 3),
        "bgra8" => (4, 1, [2, 1, 0], 3),
        other => return Err(ImageDecodeError::Encoding(other.to_string())),
    };
    let (w, h) = (m.width as usize, m.height as usize);
    let row = w * cin * depth;
    let step = m.step as usize;
    // Sizes from the message: checked, so that no product of them wraps.
    let need = h
        .checked_sub(1)
        .and_then(|rows| step.checked_mul(rows))
        .and_then(|b| b.checked_add(row));
    if step < row || need.is_none_or(|n| m.data.len() < n) || w == 0 || h == 0 {
        return Err(ImageDecodeError::Size {
            width: m.width,
            height: m.height,
            encoding: m.encoding,
            step: m.step,
            need: need.unwrap_or(usize::MAX).max(row.saturating_mul(h)),
            have: m.data.len(),
        });
    }
    let big = m.is_bigendian != 0;
    let sample = |px: &[u8], c: usize| -> u8 {
        if depth == 1 {
            px[c]
        } else {
            let b = [px[2 * c], px[2 * c + 1]];
            let v = if big {
                u16::from_be_bytes(b)
            } else {
                u16::from_le_bytes(b)
            };
            // 0..=65535 onto 0..=255, rounded.
            ((u32::from(v) + 128) / 257) as u8
        }
    };
    let mut data = Vec::with_capacity(w * h * cout as usize);
    for y in 0..h {
        let line = &m.data[y * step..y * step + row];
        for px in line.chunks_exact(cin * depth) {
            if cout == 1 {
                data.push(sample(px, 0));
            } else {
                data.extend(order.iter().map(|&c| sample(px, c)));
            }
        }
    }
    Ok(Pixels {
        t_ns,
        width: m.width,
        height: m.height,
        channels: cout,
        data,
    })
}

fn compressed_pixels(m: CompressedImage) -> Result<Pixels, ImageDecodeError> {
    let t_ns = stamp_ns(&m.header)?;
    // The format string ("jpeg", "png", "bgr8; jpeg compressed bgr8") names the codec;
    // the bytes' own signature decides, as image_transport's decoders do.
    let decoded = image::load_from_memory(&m.data).map_err(|e| ImageDecodeError::Compressed {
        format: m.format.clone(),
        detail: e.to_string(),
    })?;
    let (width, height) = (decoded.width(), decoded.height());
    let (channels, data) = match decoded {
        image::DynamicImage::ImageLuma8(g) => (1, g.into_raw()),
        image::DynamicImage::ImageLuma16(g) => (
            1,
            g.into_raw()
                .into_iter()
                .map(|v| ((u32::from(v) + 128) / 257) as u8)
                .collect(),
        ),
        other => (3, other.into_rgb8().into_raw()),
    };
    Ok(Pixels {
        t_ns,
        width,
        height,
        channels,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(t_ns: u64) -> Header {
        Header {
            stamp: Time::from_ns(t_ns),
            frame_id: "camera".into(),
        }
    }

    #[test]
    fn an_odometry_message_reads_back_as_the_pose_it_carries() {
        let q = UnitQuaternion::from_euler_angles(0.1, -0.2, 0.7);
        let mut cov = [[0.0; 6]; 6];
        for (i, row) in cov.iter_mut().enumerate() {
            row[i] = 0.01 * (i + 1) as f64;
        }
        let m = Odometry {
            header: header(1_700_000_000_123_456_789),
            child_frame_id: "base_link".into(),
            pose: PoseWithCovariance {
                pose: Pose {
                    position: Point {
                        x: 1.5,
                        y: -2.0,
                        z: 0.25,
                    },
                    orientation: RosQuaternion {
                        x: q.i,
                        y: q.j,
                        z: q.k,
                        w: q.w,
                    },
                },
                covariance: cov,
            },
            twist: TwistWithCovariance {
                twist: Twist::default(),
                covariance: [[0.0; 6]; 6],
            },
        };
        let bytes = encode(&m).unwrap();
        assert_eq!(&bytes[..4], &CDR_LE_HEADER);
        assert_eq!(decode::<Odometry>(&bytes).unwrap(), m);
        let s = pose_sample(Odometry::TYPE_NAME, &bytes).unwrap();
        assert_eq!(s.t_ns, 1_700_000_000_123_456_789);
        assert_eq!(s.pose.translation.vector, Vector3::new(1.5, -2.0, 0.25));
        assert_eq!(s.pose.rotation, q);
        assert_eq!(s.variance, [0.01, 0.02, 0.03, 0.04, 0.05, 0.06]);
    }

    /// The bytes of a PoseStamped as ROS 2 writes it (little endian): header (stamp, the
    /// frame id as a NUL-terminated string, padded to the doubles' alignment of 8), then
    /// seven doubles.
    #[test]
    fn a_pose_stamped_decodes_from_its_hand_laid_bytes() {
        let mut b = CDR_LE_HEADER.to_vec();
        b.extend(5i32.to_le_bytes());
        b.extend(7u32.to_le_bytes());
        b.extend(5u32.to_le_bytes());
        b.extend(b"odom\0"); // ends at 17 bytes after the encapsulation header
        b.extend([0u8; 7]);
        for v in [1.0f64, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0] {
            b.extend(v.to_le_bytes());
        }
        let m: PoseStamped = decode(&b).unwrap();
        assert_eq!(m.header.frame_id, "odom");
        assert_eq!(m.header.stamp, Time { sec: 5, nanosec: 7 });
        assert_eq!(m.pose.position.z, 3.0);
        assert_eq!(m.pose.orientation.w, 1.0);
    }

    #[test]
    fn bad_pose_payloads_say_what_is_wrong() {
        let e = pose_sample(PoseStamped::TYPE_NAME, &[0, 1, 0]).unwrap_err();
        assert!(e.to_string().contains("3 bytes"), "{e}");
        let e = pose_sample(PoseStamped::TYPE_NAME, &[0, 9, 0, 0, 1, 2]).unwrap_err();
        assert!(e.to_string().contains("encapsulation"), "{e}");
        let e = pose_sample(PoseStamped::TYPE_NAME, &[0, 1, 0, 0, 1, 2]).unwrap_err();
        assert!(
            e.to_string().contains("geometry_msgs/msg/PoseStamped"),
            "{e}"
        );
        let e = pose_sample("std_msgs/msg/String", &[0, 1, 0, 0]).unwrap_err();
        assert!(e.to_string().contains("std_msgs/msg/String"), "{e}");
        let mut m = PoseStamped {
            header: header(10),
            pose: Pose {
                position: Point::default(),
                orientation: RosQuaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 2.0,
                },
            },
        };
        let e = pose_sample(PoseStamped::TYPE_NAME, &encode(&m).unwrap()).unwrap_err();
        assert!(e.to_string().contains("norm 2.0"), "{e}");
        m.pose.orientation.w = 1.0;
        m.pose.position.x = f64::NAN;
        let e = pose_sample(PoseStamped::TYPE_NAME, &encode(&m).unwrap()).unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");
        m.pose.position.x = 0.0;
        m.header.stamp.sec = -1;
        let e = pose_sample(PoseStamped::TYPE_NAME, &encode(&m).unwrap()).unwrap_err();
        assert!(e.to_string().contains("epoch"), "{e}");
    }

    fn raw(encoding: &str, width: u32, height: u32, step: u32, data: Vec<u8>) -> Vec<u8> {
        encode(&Image {
            header: header(42),
            height,
            width,
            encoding: encoding.into(),
            is_bigendian: 0,
            step,
            data,
        })
        .unwrap()
    }

    #[test]
    fn raw_encodings_become_gray_or_rgb_bytes() {
        // 2x1 BGR with a padded step of 8.
        let p = image_pixels(
            Image::TYPE_NAME,
            &raw("bgr8", 2, 1, 8, vec![1, 2, 3, 4, 5, 6, 0, 0]),
        )
        .unwrap();
        assert_eq!((p.t_ns, p.channels), (42, 3));
        assert_eq!(p.data, vec![3, 2, 1, 6, 5, 4]);
        let p = image_pixels(Image::TYPE_NAME, &raw("rgba8", 1, 1, 4, vec![9, 8, 7, 255])).unwrap();
        assert_eq!(p.data, vec![9, 8, 7]);
        // 16-bit little-endian mono: 0, 65535 and 32896 (= 128 * 257).
        let mut d = Vec::new();
        for v in [0u16, 65535, 32896] {
            d.extend(v.to_le_bytes());
        }
        let p = image_pixels(Image::TYPE_NAME, &raw("mono16", 3, 1, 6, d)).unwrap();
        assert_eq!((p.channels, p.data), (1, vec![0, 255, 128]));
    }

    #[test]
    fn a_raw_image_shorter_than_its_size_or_of_an_unknown_encoding_is_refused() {
        let e = image_pixels(Image::TYPE_NAME, &raw("rgb8", 4, 4, 12, vec![0; 40])).unwrap_err();
        assert!(e.to_string().contains("needs 48 bytes, has 40"), "{e}");
        let e =
            image_pixels(Image::TYPE_NAME, &raw("bayer_rggb8", 2, 2, 2, vec![0; 4])).unwrap_err();
        assert!(e.to_string().contains("bayer_rggb8"), "{e}");
        let e = image_pixels(Image::TYPE_NAME, &raw("rgb8", 4, 4, 2, vec![0; 48])).unwrap_err();
        assert!(e.to_string().contains("step 2"), "{e}");
    }

    #[test]
    fn compressed_png_and_jpeg_decode_and_garbage_is_named() {
        let rgb =
            image::RgbImage::from_fn(8, 6, |x, y| image::Rgb([x as u8 * 30, y as u8 * 40, 99]));
        let mut png = Vec::new();
        rgb.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let m = CompressedImage {
            header: header(7),
            format: "png".into(),
            data: png,
        };
        let p = image_pixels(CompressedImage::TYPE_NAME, &encode(&m).unwrap()).unwrap();
        assert_eq!((p.width, p.height, p.channels), (8, 6, 3));
        assert_eq!(p.data, rgb.into_raw());
        let bad = CompressedImage {
            header: header(7),
            format: "jpeg".into(),
            data: vec![1, 2, 3],
        };
        let e = image_pixels(CompressedImage::TYPE_NAME, &encode(&bad).unwrap()).unwrap_err();
        assert!(e.to_string().contains("format `jpeg`"), "{e}");
    }
}
