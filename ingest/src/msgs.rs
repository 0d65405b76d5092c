//! ROS 2 message types used by the trial format, with serde derives so the `cdr` crate
//! encodes them as rosbag2 does (little-endian CDR with the 4-byte encapsulation header).
//!
//! Field order is the wire order: do not reorder fields. Fixed-size arrays (`float64[9]`,
//! `float64[36]`) serialise as tuples, without a length prefix, as CDR requires.

use serde::{Deserialize, Serialize};
use serde_big_array::BigArray;

use crate::schema;
use crate::{IngestError, Result};

/// A ROS 2 message type with its `ros2msg` schema text.
pub trait RosMessage: Serialize + for<'de> Deserialize<'de> {
    /// Type name as rosbag2 writes it in the Schema record, e.g. `sensor_msgs/msg/LaserScan`.
    const TYPE_NAME: &'static str;
    /// The full `ros2msg` definition, dependencies appended as rosbag2 does.
    fn schema_text() -> String {
        schema::full_definition(Self::TYPE_NAME)
            .expect("every RosMessage has a registered definition (checked by tests)")
    }
    /// Encode as CDR little endian with the encapsulation header.
    fn to_cdr(&self) -> Vec<u8> {
        // Serialising these plain structs into a Vec cannot fail: no maps, no unsized types.
        cdr::serialize::<_, _, cdr::CdrLe>(self, cdr::Infinite)
            .expect("CDR serialisation of a plain struct")
    }
    /// Decode from CDR bytes; `topic` names the message in the error.
    fn from_cdr(bytes: &[u8], topic: &str) -> Result<Self> {
        cdr::deserialize::<Self>(bytes).map_err(|e| IngestError::Decode {
            topic: topic.to_string(),
            type_name: Self::TYPE_NAME.to_string(),
            reason: e.to_string(),
        })
    }
}

/// CDR strings and byte arrays decoded as what they are on the wire, a `u32` length and that
/// many bytes (a string's ending in its NUL), read as a sequence of `u8`. The `cdr` crate's own
/// string and bytes readers allocate the claimed length (up to 4 GiB) before they check that
/// the input holds it, so one crafted length in a recording took gigabytes (found by the
/// `mcap_reader` fuzz target: 4.1 GB peak for a 105 kB file); a sequence only grows as its
/// elements arrive (serde caps what it reserves up front).
mod bounded {
    use serde::de::{Deserialize, Deserializer, Error};

    pub fn string<'de, D: Deserializer<'de>>(d: D) -> Result<String, D::Error> {
        let mut bytes = Vec::<u8>::deserialize(d)?;
        if bytes.last() == Some(&0) {
            bytes.pop();
        }
        String::from_utf8(bytes).map_err(D::Error::custom)
    }

    pub fn bytes<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        Vec::<u8>::deserialize(d)
    }
}

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// From nanoseconds since the epoch (or since any origin). Negative values are clamped to 0.
    pub fn from_ns(stamp_ns: u64) -> Self {
        Time {
            sec: (stamp_ns / 1_000_000_000) as i32,
            nanosec: (stamp_ns % 1_000_000_000) as u32,
        }
    }
    /// Nanoseconds; a negative `sec` maps to 0.
    pub fn to_ns(self) -> u64 {
        if self.sec < 0 {
            0
        } else {
            self.sec as u64 * 1_000_000_000 + self.nanosec as u64
        }
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    #[serde(deserialize_with = "bounded::string")]
    pub frame_id: String,
}

impl Header {
    pub fn new(stamp_ns: u64, frame_id: &str) -> Self {
        Header {
            stamp: Time::from_ns(stamp_ns),
            frame_id: frame_id.to_string(),
        }
    }
}

/// `geometry_msgs/msg/Vector3`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Point`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

impl Quaternion {
    /// Rotation about +z by `yaw_rad`.
    pub fn from_yaw(yaw_rad: f64) -> Self {
        let h = 0.5 * yaw_rad;
        Quaternion {
            x: 0.0,
            y: 0.0,
            z: h.sin(),
            w: h.cos(),
        }
    }
    /// Yaw (rotation about +z) in radians, in (-pi, pi].
    pub fn yaw_rad(&self) -> f64 {
        let siny_cosp = 2.0 * (self.w * self.z + self.x * self.y);
        let cosy_cosp = 1.0 - 2.0 * (self.y * self.y + self.z * self.z);
        siny_cosp.atan2(cosy_cosp)
    }
}

/// `geometry_msgs/msg/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

impl Pose {
    /// Planar pose: position (x, y, 0) and yaw.
    pub fn planar(x_m: f64, y_m: f64, yaw_rad: f64) -> Self {
        Pose {
            position: Point {
                x: x_m,
                y: y_m,
                z: 0.0,
            },
            orientation: Quaternion::from_yaw(yaw_rad),
        }
    }
}

/// `geometry_msgs/msg/PoseWithCovariance`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    #[serde(with = "BigArray")]
    pub covariance: [f64; 36],
}

impl Default for PoseWithCovariance {
    fn default() -> Self {
        PoseWithCovariance {
            pose: Pose::default(),
            covariance: [0.0; 36],
        }
    }
}

/// `geometry_msgs/msg/Twist`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

/// `geometry_msgs/msg/TwistWithCovariance`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    pub twist: Twist,
    #[serde(with = "BigArray")]
    pub covariance: [f64; 36],
}

impl Default for TwistWithCovariance {
    fn default() -> Self {
        TwistWithCovariance {
            twist: Twist::default(),
            covariance: [0.0; 36],
        }
    }
}

/// `geometry_msgs/msg/Transform`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/msg/TransformStamped`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    #[serde(deserialize_with = "bounded::string")]
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `sensor_msgs/msg/LaserScan`. Invariant kept by writers: beam i is at
/// `angle_min + i * angle_increment`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LaserScan {
    pub header: Header,
    pub angle_min: f32,
    pub angle_max: f32,
    pub angle_increment: f32,
    pub time_increment: f32,
    pub scan_time: f32,
    pub range_min: f32,
    pub range_max: f32,
    pub ranges: Vec<f32>,
    pub intensities: Vec<f32>,
}

impl LaserScan {
    /// A range is valid when finite and inside `[range_min, range_max]` (trial format).
    pub fn is_valid_range(&self, range_m: f32) -> bool {
        range_m.is_finite() && range_m >= self.range_min && range_m <= self.range_max
    }
}

/// `sensor_msgs/msg/Imu`. `orientation_covariance[0] == -1` means no orientation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Imu {
    pub header: Header,
    pub orientation: Quaternion,
    pub orientation_covariance: [f64; 9],
    pub angular_velocity: Vector3,
    pub angular_velocity_covariance: [f64; 9],
    pub linear_acceleration: Vector3,
    pub linear_acceleration_covariance: [f64; 9],
}

impl Default for Imu {
    fn default() -> Self {
        let mut no_orientation = [0.0; 9];
        no_orientation[0] = -1.0;
        Imu {
            header: Header::default(),
            orientation: Quaternion::default(),
            orientation_covariance: no_orientation,
            angular_velocity: Vector3::default(),
            angular_velocity_covariance: [0.0; 9],
            linear_acceleration: Vector3::default(),
            linear_acceleration_covariance: [0.0; 9],
        }
    }
}

/// `sensor_msgs/msg/CompressedImage`; `format` is `png` or `jpeg`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    #[serde(deserialize_with = "bounded::string")]
    pub format: String,
    #[serde(
        serialize_with = "serde_bytes::serialize",
        deserialize_with = "bounded::bytes"
    )]
    pub data: Vec<u8>,
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sensor_msgs/msg/CameraInfo`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    #[serde(deserialize_with = "bounded::string")]
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}

/// `nav_msgs/msg/Odometry`: wheel odometry, `odom` → `base_link`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Odometry {
    pub header: Header,
    #[serde(deserialize_with = "bounded::string")]
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

/// `tf2_msgs/msg/TFMessage`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}

/// `std_msgs/msg/String`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct StringMsg {
    #[serde(deserialize_with = "bounded::string")]
    pub data: String,
}

macro_rules! ros_message {
    ($t:ty, $name:literal) => {
        impl RosMessage for $t {
            const TYPE_NAME: &'static str = $name;
        }
    };
}

ros_message!(LaserScan, "sensor_msgs/msg/LaserScan");
ros_message!(Imu, "sensor_msgs/msg/Imu");
ros_message!(CompressedImage, "sensor_msgs/msg/CompressedImage");
ros_message!(CameraInfo, "sensor_msgs/msg/CameraInfo");
ros_message!(Odometry, "nav_msgs/msg/Odometry");
ros_message!(PoseStamped, "geometry_msgs/msg/PoseStamped");
ros_message!(TfMessage, "tf2_msgs/msg/TFMessage");
ros_message!(StringMsg, "std_msgs/msg/String");

/// Every type name this crate can encode and decode.
pub const KNOWN_TYPES: &[&str] = &[
    LaserScan::TYPE_NAME,
    Imu::TYPE_NAME,
    CompressedImage::TYPE_NAME,
    CameraInfo::TYPE_NAME,
    Odometry::TYPE_NAME,
    PoseStamped::TYPE_NAME,
    TfMessage::TYPE_NAME,
    StringMsg::TYPE_NAME,
];

/// Check that `bytes` decode as `type_name`; used by the recorder and validator for bytes that
/// arrive already serialised.
pub fn check_decodes(type_name: &str, bytes: &[u8], topic: &str) -> Result<()> {
    match type_name {
        "sensor_msgs/msg/LaserScan" => LaserScan::from_cdr(bytes, topic).map(drop),
        "sensor_msgs/msg/Imu" => Imu::from_cdr(bytes, topic).map(drop),
        "sensor_msgs/msg/CompressedImage" => CompressedImage::from_cdr(bytes, topic).map(drop),
        "sensor_msgs/msg/CameraInfo" => CameraInfo::from_cdr(bytes, topic).map(drop),
        "nav_msgs/msg/Odometry" => Odometry::from_cdr(bytes, topic).map(drop),
        "geometry_msgs/msg/PoseStamped" => PoseStamped::from_cdr(bytes, topic).map(drop),
        "tf2_msgs/msg/TFMessage" => TfMessage::from_cdr(bytes, topic).map(drop),
        "std_msgs/msg/String" => StringMsg::from_cdr(bytes, topic).map(drop),
        other => Err(IngestError::UnknownType {
            topic: topic.to_string(),
            type_name: other.to_string(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip<M: RosMessage + PartialEq + std::fmt::Debug>(m: M) {
        let bytes = m.to_cdr();
        assert_eq!(
            &bytes[..4],
            &[0, 1, 0, 0],
            "CDR little-endian encapsulation header"
        );
        let back = M::from_cdr(&bytes, "/t").unwrap();
        assert_eq!(back, m, "{}", M::TYPE_NAME);
        assert!(M::schema_text().len() > 10);
        check_decodes(M::TYPE_NAME, &bytes, "/t").unwrap();
        // Truncated bytes must fail with an error naming the topic, not panic.
        if bytes.len() > 8 {
            let err = M::from_cdr(&bytes[..bytes.len() / 2], "/half")
                .unwrap_err()
                .to_string();
            assert!(err.contains("/half") && err.contains(M::TYPE_NAME), "{err}");
        }
    }

    fn header() -> Header {
        Header::new(1_700_000_000_123_456_789, "laser")
    }

    #[test]
    fn every_type_round_trips_through_cdr() {
        round_trip(
            LaserScan {
                header: header(),
                angle_min: -1.57,
                angle_max: 1.57,
                angle_increment: 0.006,
                time_increment: 1e-5,
                scan_time: 0.1,
                range_min: 0.02,
                range_max: 4.0,
                ranges: vec![1.0, f32::NAN, 2.5],
                intensities: vec![],
            }
            .with_nan_fixed(),
        );
        let mut imu = Imu {
            header: header(),
            ..Default::default()
        };
        imu.angular_velocity.z = 0.25;
        imu.orientation_covariance[8] = 3.0;
        round_trip(imu);
        round_trip(CompressedImage {
            header: header(),
            format: "png".into(),
            data: vec![137, 80, 78, 71, 0, 255],
        });
        round_trip(CameraInfo {
            header: header(),
            height: 768,
            width: 1024,
            distortion_model: "plumb_bob".into(),
            d: vec![0.1, -0.2, 0.0, 0.0, 0.1],
            k: [1000.0, 0.0, 511.13, 0.0, 1000.0, 371.68, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [1.0; 12],
            binning_x: 1,
            binning_y: 2,
            roi: RegionOfInterest {
                x_offset: 1,
                y_offset: 2,
                height: 3,
                width: 4,
                do_rectify: true,
            },
        });
        let mut odom = Odometry {
            header: Header::new(5, "odom"),
            child_frame_id: "base_link".into(),
            ..Default::default()
        };
        odom.pose.pose = Pose::planar(1.0, 2.0, 0.3);
        odom.pose.covariance[35] = 0.01;
        odom.twist.twist.linear.x = 0.5;
        round_trip(odom);
        round_trip(PoseStamped {
            header: Header::new(9, "map"),
            pose: Pose::planar(0.9, 0.9, -2.35),
        });
        round_trip(TfMessage {
            transforms: vec![TransformStamped {
                header: Header::new(0, "base_link"),
                child_frame_id: "laser".into(),
                transform: Transform {
                    translation: Vector3 {
                        x: 0.3,
                        y: 0.0,
                        z: 0.2,
                    },
                    rotation: Quaternion::from_yaw(0.01),
                },
            }],
        });
        round_trip(StringMsg {
            data: r#"{"event":"segment_end","segment":1}"#.into(),
        });
    }

    #[test]
    fn yaw_survives_quaternion() {
        for yaw in [-3.0, -1.0, 0.0, 0.5, 3.1] {
            assert!((Quaternion::from_yaw(yaw).yaw_rad() - yaw).abs() < 1e-12);
        }
    }

    #[test]
    fn unknown_type_is_an_error() {
        assert!(matches!(
            check_decodes("foo/msg/Bar", &[0, 1, 0, 0], "/x"),
            Err(IngestError::UnknownType { .. })
        ));
    }

    impl LaserScan {
        /// NaN != NaN: replace NaN by +inf so equality can be checked (both are invalid beams).
        fn with_nan_fixed(mut self) -> Self {
            for r in &mut self.ranges {
                if r.is_nan() {
                    *r = f32::INFINITY;
                }
            }
            self
        }
    }
}
