//! rosbag2 flights in MCAP (`gatelight import mcap`, docs/ROS2.md): a bag's topics
//! listed as `ros2 bag info` lists them, and a camera topic with a pose topic turned into
//! a recorded sequence. Each frame takes the pose at its header stamp, interpolated
//! between the two pose messages around it (at most `max_gap_ns` apart), so the
//! sequence's labels come from the pose the drone had when the camera exposed the frame.
//!
//! The bag is read twice from a memory map: first every pose (few and small), then the
//! frames, which go to the sequence one by one. A message that does not decode is
//! skipped and counted with its channel and index; an image of an encoding gatelight
//! does not read, or a file cut short, ends the import with every frame before it kept.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use gatelight_sensors::ros_msgs::{self, IMAGE_TYPES, ImageDecodeError, POSE_TYPES};
use gatelight_sensors::track::{PoseSample, PoseTrack};
use gatelight_vision::camera::{Extrinsics, KannalaBrandt};
use gatelight_vision::labels::{LabelConfig, Pose};
use thiserror::Error;

use crate::recorder::{AspectMismatch, RecordError, RecordingSpec, SequenceWriter};
use crate::sequence::{GateGeometry, Provenance, SequenceMeta, TimedPose};

/// The message encoding of ROS 2 in MCAP.
pub const CDR: &str = "cdr";

#[derive(Debug, Error)]
pub enum BagError {
    #[error("{path}: {source}", path = path.display())]
    Open {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not an MCAP file: {detail}", path = path.display())]
    NotMcap { path: PathBuf, detail: String },
    #[error("{path}: after message {index}: {detail}", path = path.display())]
    Read {
        path: PathBuf,
        /// Messages read before the damage.
        index: u64,
        detail: String,
    },
    #[error("{path}: no topic `{topic}` (the bag has {known})", path = path.display())]
    NoTopic {
        path: PathBuf,
        topic: String,
        known: String,
    },
    #[error("{path}: topic `{topic}` carries `{found}`, not {wanted}", path = path.display())]
    TopicType {
        path: PathBuf,
        topic: String,
        found: String,
        wanted: String,
    },
    #[error("{path}: topic `{topic}` is encoded as `{found}`, not ROS 2's `cdr`", path = path.display())]
    MessageEncoding {
        path: PathBuf,
        topic: String,
        found: String,
    },
    #[error("{path}: no usable pose on `{topic}` ({bad} bad)", path = path.display())]
    NoPoses {
        path: PathBuf,
        topic: String,
        bad: usize,
    },
    #[error(transparent)]
    Write(#[from] RecordError),
    #[error("the bag's frames: {0}")]
    Calibration(#[from] AspectMismatch),
}

/// One topic of a bag.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TopicInfo {
    pub topic: String,
    /// The schema's name, such as `sensor_msgs/msg/Image` (empty without a schema).
    #[serde(rename = "type")]
    pub type_name: String,
    pub message_encoding: String,
    pub count: u64,
    /// Log times of the first and last message, ns.
    pub first_ns: u64,
    pub last_ns: u64,
}

/// What `--list` prints.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BagInfo {
    pub messages: u64,
    pub topics: Vec<TopicInfo>,
    /// Where reading stopped early (a file cut short), with the messages before it listed.
    pub damage: Option<String>,
}

/// The most a bag's record or a chunk's decompressed records may declare (256 MiB): above
/// any camera frame (an 8K RGB image of 16 bits is 200 MB), and the bound on what a
/// damaged length can make the reader allocate (the `mcap` crate zero-fills the space for
/// a record before decompressing into it).
pub const RECORD_LIMIT: usize = 256 << 20;

/// A bag mapped into memory.
pub struct Bag {
    path: PathBuf,
    map: memmap2::Mmap,
}

impl Bag {
    pub fn open(path: &Path) -> Result<Self, BagError> {
        let open = |source| BagError::Open {
            path: path.to_path_buf(),
            source,
        };
        let file = std::fs::File::open(path).map_err(open)?;
        // SAFETY: the map is only read; a bag rewritten while it is imported gives wrong
        // bytes, which every read below checks, never undefined behaviour in safe code
        // beyond what the reader's bounds checks catch.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(open)?;
        if !map.starts_with(mcap::MAGIC) {
            return Err(BagError::NotMcap {
                path: path.to_path_buf(),
                detail: "it does not start with MCAP's magic bytes".into(),
            });
        }
        Ok(Self {
            path: path.to_path_buf(),
            map,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Every message in file order, then where the file was damaged, if it was.
    fn for_each(
        &self,
        mut each: impl FnMut(&mcap::Message<'_>) -> Result<Flow, BagError>,
    ) -> Result<Option<BagError>, BagError> {
        // A bag cut short has no end magic; its messages up to the cut are still read.
        // The sans-io reader, fed here, because `mcap::MessageStream` bounds no record
        // inside a chunk: one declaring 107 TB was allocated whole (fuzz/mcap_bag).
        let mut reader = mcap::sans_io::MessageReader::new_with_options(
            mcap::sans_io::LinearReaderOptions::default()
                .with_skip_end_magic(true)
                .with_record_length_limit(RECORD_LIMIT),
        );
        let mut unread: &[u8] = &self.map;
        let mut index = 0u64;
        while let Some(event) = reader.next_event() {
            match event {
                Ok(mcap::sans_io::MessageReadEvent::ReadRequest(want)) => {
                    // Never more than the file holds, whatever a record declares.
                    let n = want.min(unread.len());
                    reader.insert(n).copy_from_slice(&unread[..n]);
                    reader.notify_read(n);
                    unread = &unread[n..];
                }
                Ok(mcap::sans_io::MessageReadEvent::Message(m)) => {
                    index += 1;
                    if each(&m)? == Flow::Stop {
                        return Ok(None);
                    }
                }
                Err(e) => {
                    return Ok(Some(BagError::Read {
                        path: self.path.clone(),
                        index,
                        detail: e.to_string(),
                    }));
                }
            }
        }
        Ok(None)
    }

    /// The bag's topics with their types and counts, as `ros2 bag info` lists them.
    pub fn info(&self) -> Result<BagInfo, BagError> {
        let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
        let mut messages = 0;
        let damage = self.for_each(|m| {
            messages += 1;
            let t = topics
                .entry(m.channel.topic.clone())
                .or_insert_with(|| TopicInfo {
                    topic: m.channel.topic.clone(),
                    type_name: m
                        .channel
                        .schema
                        .as_ref()
                        .map(|s| s.name.clone())
                        .unwrap_or_default(),
                    message_encoding: m.channel.message_encoding.clone(),
                    count: 0,
                    first_ns: m.log_time,
                    last_ns: m.log_time,
                });
            t.count += 1;
            t.first_ns = t.first_ns.min(m.log_time);
            t.last_ns = t.last_ns.max(m.log_time);
            Ok(Flow::Go)
        })?;
        Ok(BagInfo {
            messages,
            topics: topics.into_values().collect(),
            damage: damage.map(|e| e.to_string()),
        })
    }

    /// Checks that `topic` is in the bag, encoded as CDR, with one of `types`.
    fn check_topic(&self, info: &BagInfo, topic: &str, types: &[&str]) -> Result<String, BagError> {
        let Some(t) = info.topics.iter().find(|t| t.topic == topic) else {
            return Err(BagError::NoTopic {
                path: self.path.clone(),
                topic: topic.into(),
                known: if info.topics.is_empty() {
                    "no topics".into()
                } else {
                    info.topics
                        .iter()
                        .map(|t| format!("{} ({})", t.topic, t.type_name))
                        .collect::<Vec<_>>()
                        .join(", ")
                },
            });
        };
        if t.message_encoding != CDR {
            return Err(BagError::MessageEncoding {
                path: self.path.clone(),
                topic: topic.into(),
                found: t.message_encoding.clone(),
            });
        }
        if !types.contains(&t.type_name.as_str()) {
            return Err(BagError::TopicType {
                path: self.path.clone(),
                topic: topic.into(),
                found: t.type_name.clone(),
                wanted: types.join(" or "),
            });
        }
        Ok(t.type_name.clone())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Flow {
    Go,
    Stop,
}

/// What an imported sequence is, besides its frames and poses.
#[derive(Debug, Clone)]
pub struct ImportSetup {
    pub image_topic: String,
    pub pose_topic: String,
    /// The widest gap between the two poses a frame's pose is interpolated from.
    pub max_gap_ns: u64,
    /// The camera's calibration at any size of the frames' aspect ratio; none: the lab's
    /// lens.
    pub camera: Option<KannalaBrandt>,
    pub extrinsics: Extrinsics,
    /// Stored frame size; none: the bag's.
    pub size: Option<(u32, u32)>,
    pub light_percent: f64,
    pub gate: GateGeometry,
    pub label: LabelConfig,
    pub name: String,
}

impl ImportSetup {
    /// Frames on `image_topic`, poses on `pose_topic`, written as the recording `name`:
    /// poses interpolated across gaps of up to 100 ms, the lab's lens and camera mount,
    /// the bag's frame size, full light, the paper's gates and labelling.
    pub fn new(image_topic: &str, pose_topic: &str, name: &str) -> Self {
        Self {
            image_topic: image_topic.into(),
            pose_topic: pose_topic.into(),
            max_gap_ns: 100_000_000,
            camera: None,
            extrinsics: Extrinsics::lab_default(),
            size: None,
            light_percent: 100.0,
            gate: GateGeometry::default(),
            label: LabelConfig::default(),
            name: name.into(),
        }
    }
}

/// A message that was skipped, with where it is.
#[derive(Debug, Clone, PartialEq)]
pub struct Skipped {
    pub topic: String,
    /// Its index among the topic's messages, from 0.
    pub index: u64,
    pub reason: String,
}

impl std::fmt::Display for Skipped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "`{}` message {}: {}",
            self.topic, self.index, self.reason
        )
    }
}

#[derive(Debug)]
pub struct ImportReport {
    pub frames: usize,
    pub poses: usize,
    pub image_messages: u64,
    /// Frames without a pose at their stamp (before the first, after the last, or in a
    /// gap wider than allowed).
    pub no_pose: usize,
    /// Frames whose stamp is not after the frame before.
    pub out_of_order: usize,
    /// Messages that did not decode: the first [`SKIPPED_KEPT`], and how many in all.
    pub skipped: Vec<Skipped>,
    pub skipped_count: usize,
    /// Why the import ended before the bag's end (a file cut short, an unknown image
    /// encoding): every frame before it is in the sequence.
    pub stopped: Option<String>,
}

/// How many skipped messages a report lists one by one.
pub const SKIPPED_KEPT: usize = 20;

impl ImportReport {
    fn skip(&mut self, topic: &str, index: u64, reason: String) {
        self.skipped_count += 1;
        if self.skipped.len() < SKIPPED_KEPT {
            self.skipped.push(Skipped {
                topic: topic.into(),
                index,
                reason,
            });
        }
    }
}

/// Imports `setup.image_topic` with the poses of `setup.pose_topic` into a new recorded
/// sequence at `out`; `info` is the bag's ([`Bag::info`], read once by the caller too, for
/// its progress bar); `on_frame` is called after each image message.
pub fn import(
    bag: &Bag,
    info: &BagInfo,
    out: &Path,
    setup: &ImportSetup,
    mut on_frame: impl FnMut(u64),
) -> Result<ImportReport, BagError> {
    let image_type = bag.check_topic(info, &setup.image_topic, IMAGE_TYPES)?;
    let pose_type = bag.check_topic(info, &setup.pose_topic, POSE_TYPES)?;
    let mut report = ImportReport {
        frames: 0,
        poses: 0,
        image_messages: 0,
        no_pose: 0,
        out_of_order: 0,
        skipped: Vec::new(),
        skipped_count: 0,
        stopped: info.damage.clone(),
    };

    let pose_count = info
        .topics
        .iter()
        .find(|t| t.topic == setup.pose_topic)
        .map_or(0, |t| t.count as usize);
    let mut track = PoseTrack::new(pose_count);
    let mut index = 0u64;
    bag.for_each(|m| {
        if m.channel.topic == setup.pose_topic {
            match ros_msgs::pose_sample(&pose_type, &m.data) {
                Ok(s) => match track.push(s) {
                    Ok(()) => report.poses += 1,
                    Err(e) => report.skip(&setup.pose_topic, index, e.to_string()),
                },
                Err(e) => report.skip(&setup.pose_topic, index, e.to_string()),
            }
            index += 1;
        }
        Ok(Flow::Go)
    })?;
    if track.is_empty() {
        return Err(BagError::NoPoses {
            path: bag.path.clone(),
            topic: setup.pose_topic.clone(),
            bad: report.skipped_count,
        });
    }

    let mut writer: Option<SequenceWriter> = None;
    let mut last_t: Option<u64> = None;
    let mut index = 0u64;
    let mut failed: Option<BagError> = None;
    bag.for_each(|m| {
        if m.channel.topic != setup.image_topic {
            return Ok(Flow::Go);
        }
        let i = index;
        index += 1;
        report.image_messages += 1;
        on_frame(report.image_messages);
        let pixels = match ros_msgs::image_pixels(&image_type, &m.data) {
            Ok(p) => p,
            Err(e @ ImageDecodeError::Encoding(_)) => {
                report.stopped = Some(format!("`{}` message {i}: {e}", setup.image_topic));
                return Ok(Flow::Stop);
            }
            Err(e) => {
                report.skip(&setup.image_topic, i, e.to_string());
                return Ok(Flow::Go);
            }
        };
        if last_t.is_some_and(|t| pixels.t_ns <= t) {
            report.out_of_order += 1;
            return Ok(Flow::Go);
        }
        let pose: PoseSample = match track.at_final(pixels.t_ns, setup.max_gap_ns) {
            Ok(p) => p,
            Err(_) => {
                report.no_pose += 1;
                return Ok(Flow::Go);
            }
        };
        if writer.is_none() {
            let meta = match sequence_meta(setup, pixels.width, pixels.height) {
                Ok(m) => m,
                Err(e) => {
                    failed = Some(e);
                    return Ok(Flow::Stop);
                }
            };
            writer = Some(SequenceWriter::create(out, meta)?);
        }
        let Some(w) = writer.as_mut() else {
            return Ok(Flow::Stop);
        };
        w.append(
            pixels.data,
            pixels.width,
            pixels.height,
            pixels.channels,
            TimedPose {
                t_ns: pixels.t_ns,
                pose: Pose {
                    position: pose.pose.translation.vector,
                    orientation: pose.pose.rotation,
                },
            },
        )?;
        last_t = Some(pixels.t_ns);
        report.frames += 1;
        Ok(Flow::Go)
    })?;
    if let Some(e) = failed {
        return Err(e);
    }
    if let Some(w) = writer {
        w.finish()?;
    }
    Ok(report)
}

/// The sequence.toml of an import: the calibration (the lab's lens scaled to the frames
/// without one) scaled to the stored size.
fn sequence_meta(setup: &ImportSetup, width: u32, height: u32) -> Result<SequenceMeta, BagError> {
    let spec = RecordingSpec {
        name: setup.name.clone(),
        light_percent: setup.light_percent,
        camera: setup
            .camera
            .unwrap_or_else(|| KannalaBrandt::LAB_1440X1080.scaled(width, height)),
        extrinsics: setup.extrinsics,
        gate: setup.gate,
        label: setup.label,
        provenance: Provenance {
            source: "imported".into(),
            tool: format!("gatelight import mcap {}", env!("CARGO_PKG_VERSION")),
            seed: None,
            notes: Some(format!(
                "rosbag2 MCAP: images from `{}`, poses from `{}`",
                setup.image_topic, setup.pose_topic
            )),
        },
    };
    Ok(spec.meta((width, height), setup.size)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sequence::Sequence;
    use gatelight_sensors::ros_msgs::{
        Header, Image, Point, PoseStamped, RosMessage, RosQuaternion, Time, encode,
    };
    use std::io::Write;

    fn header(t_ns: u64) -> Header {
        Header {
            stamp: Time::from_ns(t_ns),
            frame_id: "f".into(),
        }
    }

    fn image(t_ns: u64, encoding: &str, value: u8) -> Vec<u8> {
        encode(&Image {
            header: header(t_ns),
            height: 48,
            width: 64,
            encoding: encoding.into(),
            is_bigendian: 0,
            step: 64,
            data: vec![value; 64 * 48],
        })
        .unwrap()
    }

    fn pose(t_ns: u64, x: f64) -> Vec<u8> {
        encode(&PoseStamped {
            header: header(t_ns),
            pose: ros_msgs::Pose {
                position: Point { x, y: 0.0, z: 1.0 },
                orientation: RosQuaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                },
            },
        })
        .unwrap()
    }

    /// A bag of (topic, type, log time, payload) in that order, in zstd chunks of about
    /// 16 kB (rosbag2's are larger; small ones put a cut inside the messages).
    fn write_bag(path: &Path, messages: &[(&str, &str, u64, Vec<u8>)]) {
        let mut w = mcap::WriteOptions::new()
            .chunk_size(Some(16_384))
            .create(std::io::BufWriter::new(
                std::fs::File::create(path).unwrap(),
            ))
            .unwrap();
        let mut channels: BTreeMap<String, u16> = BTreeMap::new();
        for (seq, (topic, ty, t, data)) in messages.iter().enumerate() {
            let id = match channels.get(*topic) {
                Some(id) => *id,
                None => {
                    let schema = w.add_schema(ty, "ros2msg", b"").unwrap();
                    let id = w.add_channel(schema, topic, CDR, &BTreeMap::new()).unwrap();
                    channels.insert(topic.to_string(), id);
                    id
                }
            };
            w.write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: id,
                    sequence: seq as u32,
                    log_time: *t,
                    publish_time: *t,
                },
                data,
            )
            .unwrap();
        }
        w.finish().unwrap();
    }

    fn setup() -> ImportSetup {
        ImportSetup {
            light_percent: 50.0,
            ..ImportSetup::new("/cam", "/pose", "bag")
        }
    }

    const MS: u64 = 1_000_000;

    #[test]
    fn frames_take_the_pose_interpolated_at_their_stamp() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("b.mcap");
        let t0 = 1_000_000_000_000;
        write_bag(
            &path,
            &[
                ("/pose", PoseStamped::TYPE_NAME, t0, pose(t0, 0.0)),
                (
                    "/cam",
                    Image::TYPE_NAME,
                    t0 + 25 * MS,
                    image(t0 + 25 * MS, "mono8", 10),
                ),
                (
                    "/pose",
                    PoseStamped::TYPE_NAME,
                    t0 + 50 * MS,
                    pose(t0 + 50 * MS, 1.0),
                ),
                (
                    "/pose",
                    PoseStamped::TYPE_NAME,
                    t0 + 100 * MS,
                    pose(t0 + 100 * MS, 2.0),
                ),
                (
                    "/cam",
                    Image::TYPE_NAME,
                    t0 + 60 * MS,
                    image(t0 + 60 * MS, "mono8", 20),
                ),
                // 200 ms to the next pose: the frame between is in too wide a gap.
                (
                    "/pose",
                    PoseStamped::TYPE_NAME,
                    t0 + 300 * MS,
                    pose(t0 + 300 * MS, 3.0),
                ),
                (
                    "/cam",
                    Image::TYPE_NAME,
                    t0 + 150 * MS,
                    image(t0 + 150 * MS, "mono8", 30),
                ),
                (
                    "/cam",
                    Image::TYPE_NAME,
                    t0 + 400 * MS,
                    image(t0 + 400 * MS, "mono8", 40),
                ),
                ("/cam", Image::TYPE_NAME, t0 + 250 * MS, vec![0, 1, 0, 0, 9]),
            ],
        );
        let bag = Bag::open(&path).unwrap();
        let info = bag.info().unwrap();
        assert_eq!(info.messages, 9);
        assert_eq!(
            info.topics
                .iter()
                .map(|t| (t.topic.as_str(), t.count))
                .collect::<Vec<_>>(),
            [("/cam", 5), ("/pose", 4)]
        );
        let out = tmp.path().join("seq");
        let mut seen = 0;
        let r = import(&bag, &info, &out, &setup(), |n| seen = n).unwrap();
        assert_eq!((r.frames, r.poses, r.no_pose, seen), (2, 4, 2, 5));
        assert_eq!(r.skipped_count, 1);
        assert!(
            r.skipped[0].to_string().contains("`/cam` message 4"),
            "{}",
            r.skipped[0]
        );
        assert!(r.stopped.is_none());
        let mut seq = Sequence::open(&out).unwrap();
        seq.check_frames();
        assert!(seq.issues.is_empty(), "{:?}", seq.issues);
        let poses = seq.poses.unwrap();
        assert_eq!(poses[0].t_ns, t0 + 25 * MS);
        assert!((poses[0].pose.position.x - 0.5).abs() < 1e-12);
        assert!((poses[1].pose.position.x - 1.2).abs() < 1e-12);
        assert_eq!(seq.meta.camera.width, 64);
        assert_eq!(seq.meta.light_percent, 50.0);
        assert_eq!(seq.meta.provenance.source, "imported");
    }

    #[test]
    fn a_bag_cut_short_keeps_every_frame_before_the_cut() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("b.mcap");
        let t0 = 5_000_000_000;
        let mut messages = Vec::new();
        for i in 0..40u64 {
            let t = t0 + i * 33 * MS;
            messages.push(("/pose", PoseStamped::TYPE_NAME, t, pose(t, i as f64 * 0.1)));
            messages.push(("/cam", Image::TYPE_NAME, t, image(t, "mono8", i as u8)));
        }
        write_bag(&path, &messages);
        let whole = std::fs::read(&path).unwrap();
        let cut = tmp.path().join("cut.mcap");
        std::fs::File::create(&cut)
            .unwrap()
            .write_all(&whole[..whole.len() * 2 / 3])
            .unwrap();
        let bag = Bag::open(&cut).unwrap();
        let info = bag.info().unwrap();
        assert!(
            info.damage
                .as_deref()
                .is_some_and(|d| d.contains("cut.mcap")),
            "{info:?}"
        );
        let out = tmp.path().join("seq");
        let r = import(&bag, &info, &out, &setup(), |_| {}).unwrap();
        assert!(r.stopped.is_some());
        assert!(r.frames > 0 && r.frames < 40, "{}", r.frames);
        let mut seq = Sequence::open(&out).unwrap();
        seq.check_frames();
        assert_eq!(seq.frame_count, r.frames);
        assert!(seq.issues.is_empty(), "{:?}", seq.issues);
    }

    #[test]
    fn a_record_declaring_a_huge_length_is_damage_not_an_allocation() {
        // Found by fuzz/mcap_bag: a six-frame bag whose second zstd chunk, damaged, holds a
        // record declaring 107 TB; `mcap::MessageStream` reserved it whole (no bound inside
        // chunks), which aborts the process where the allocation fails.
        let bag =
            include_bytes!("../../fuzz/seeds/corpus/mcap_bag/huge-record-in-a-zstd-chunk.mcap");
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("huge.mcap");
        std::fs::write(&path, bag).unwrap();
        let bag = Bag::open(&path).unwrap();
        let info = bag.info().unwrap();
        let damage = info.damage.clone().unwrap_or_default();
        assert!(damage.contains("huge.mcap"), "{info:?}");
        assert!(damage.contains("message 4"), "{info:?}");
        assert_eq!(info.messages, 4, "{info:?}");
    }

    #[test]
    fn an_unknown_encoding_stops_with_the_frames_before_it_kept() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("b.mcap");
        let t0 = 5_000_000_000;
        let mut messages = Vec::new();
        for i in 0..6u64 {
            let t = t0 + i * 33 * MS;
            let enc = if i < 3 { "mono8" } else { "bayer_rggb8" };
            messages.push(("/pose", PoseStamped::TYPE_NAME, t, pose(t, 0.0)));
            messages.push(("/cam", Image::TYPE_NAME, t, image(t, enc, 1)));
        }
        write_bag(&path, &messages);
        let out = tmp.path().join("seq");
        let bag = Bag::open(&path).unwrap();
        let r = import(&bag, &bag.info().unwrap(), &out, &setup(), |_| {}).unwrap();
        assert_eq!(r.frames, 3);
        let stopped = r.stopped.unwrap();
        assert!(
            stopped.contains("`/cam` message 3") && stopped.contains("bayer_rggb8"),
            "{stopped}"
        );
        assert_eq!(Sequence::open(&out).unwrap().frame_count, 3);
    }

    #[test]
    fn wrong_topics_and_files_are_named() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("b.mcap");
        write_bag(
            &path,
            &[
                ("/pose", PoseStamped::TYPE_NAME, 1, pose(1, 0.0)),
                ("/cam", Image::TYPE_NAME, 1, image(1, "mono8", 1)),
            ],
        );
        let bag = Bag::open(&path).unwrap();
        let info = bag.info().unwrap();
        let out = tmp.path().join("seq");
        let mut s = setup();
        s.image_topic = "/nope".into();
        let e = import(&bag, &info, &out, &s, |_| {})
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("no topic `/nope`") && e.contains("/cam (sensor_msgs/msg/Image)"),
            "{e}"
        );
        let mut s = setup();
        s.pose_topic = "/cam".into();
        let e = import(&bag, &info, &out, &s, |_| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("carries `sensor_msgs/msg/Image`"), "{e}");
        let not = tmp.path().join("not.mcap");
        std::fs::write(&not, b"hello").unwrap();
        let e = Bag::open(&not).err().unwrap().to_string();
        assert!(e.contains("not.mcap") && e.contains("magic"), "{e}");
        assert!(!out.exists());
    }
}
