//! Interop with implementations nobody here wrote: Python `mcap-ros2-support` decodes what
//! fieldcal writes, and fieldcal reads a real rosbag2 recording.

use std::collections::BTreeMap;
use std::io::Cursor;

use fieldcal_ingest::msgs::*;
use fieldcal_ingest::read::{read_bytes, read_file};
use fieldcal_ingest::write::{TrialWriter, WriterOptions};
use fieldcal_tests::*;

/// One message of every type, with values that exercise alignment, strings, sequences,
/// fixed arrays, NaN and bytes.
fn every_type_recording(options: &WriterOptions) -> Vec<u8> {
    let mut w = TrialWriter::new(Cursor::new(Vec::new()), options).unwrap();
    let h = |t: u64, f: &str| Header::new(1_765_000_000_000_000_000 + t, f);
    for i in 0..3u64 {
        w.write(
            "/scan",
            i,
            &LaserScan {
                header: h(i, "laser"),
                angle_min: -std::f32::consts::FRAC_PI_2,
                angle_max: std::f32::consts::FRAC_PI_2,
                angle_increment: std::f32::consts::FRAC_PI_6,
                time_increment: 1e-4,
                scan_time: 0.1,
                range_min: 0.02,
                range_max: 5.6,
                ranges: vec![0.5, 1.25, f32::NAN, 2.0, 3.5, f32::INFINITY, 1.0],
                intensities: vec![10.0; 7],
            },
        )
        .unwrap();
        let mut imu = Imu {
            header: h(i, "base_link"),
            ..Default::default()
        };
        imu.angular_velocity = Vector3 {
            x: 0.001,
            y: -0.002,
            z: 0.25 + i as f64,
        };
        imu.linear_acceleration.z = 9.81;
        imu.angular_velocity_covariance[4] = 1e-6;
        w.write("/imu", i, &imu).unwrap();
        w.write(
            "/camera/image/compressed",
            i,
            &CompressedImage {
                header: h(i, "camera"),
                format: "png".into(),
                data: (0..=255u8).chain([i as u8]).collect(),
            },
        )
        .unwrap();
        w.write(
            "/camera/camera_info",
            i,
            &CameraInfo {
                header: h(i, "camera"),
                height: 768,
                width: 1024,
                distortion_model: "plumb_bob".into(),
                d: vec![0.1253, -0.252, -0.001, -0.009, 0.111],
                k: [1000.0, 0.0, 511.13, 0.0, 1000.0, 371.68, 0.0, 0.0, 1.0],
                r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p: [
                    1000.0, 0.0, 511.13, 0.0, 0.0, 1000.0, 371.68, 0.0, 0.0, 0.0, 1.0, 0.0,
                ],
                binning_x: 0,
                binning_y: 0,
                roi: RegionOfInterest {
                    x_offset: 1,
                    y_offset: 2,
                    height: 3,
                    width: 4,
                    do_rectify: true,
                },
            },
        )
        .unwrap();
        let mut odom = Odometry {
            header: h(i, "odom"),
            child_frame_id: "base_link".into(),
            ..Default::default()
        };
        odom.pose.pose = Pose::planar(1.5 + i as f64, -0.25, 0.3);
        odom.pose.covariance[0] = 0.01;
        odom.pose.covariance[35] = 0.02;
        odom.twist.twist.linear.x = 0.5;
        odom.twist.covariance[7] = 0.5;
        w.write("/odom", i, &odom).unwrap();
        w.write(
            "/ground_truth/pose",
            i,
            &PoseStamped {
                header: h(i, "map"),
                pose: Pose::planar(0.9, 0.9, -2.356),
            },
        )
        .unwrap();
        w.write(
            "/tf_static",
            i,
            &TfMessage {
                transforms: vec![
                    TransformStamped {
                        header: h(i, "base_link"),
                        child_frame_id: "laser".into(),
                        transform: Transform {
                            translation: Vector3 {
                                x: 0.2,
                                y: 0.0,
                                z: 0.25,
                            },
                            rotation: Quaternion::from_yaw(0.01),
                        },
                    },
                    TransformStamped {
                        header: h(i, "base_link"),
                        child_frame_id: "camera".into(),
                        transform: Transform::default(),
                    },
                ],
            },
        )
        .unwrap();
        w.write(
            "/trial/events",
            i,
            &StringMsg {
                data: format!("{{\"event\":\"segment_end\",\"segment\":{i}}} ünïcode"),
            },
        )
        .unwrap();
    }
    w.finish().unwrap().into_inner()
}

#[test]
fn python_mcap_ros2_decodes_every_message_fieldcal_writes_with_the_same_values() {
    // Every chunk compression the recorder writes: the default (images stored, the rest zstd),
    // lz4 images, and each compression for every topic.
    for settings in [
        &[][..],
        &["/camera/image/compressed=lz4"][..],
        &["*=none"][..],
        &["*=lz4"][..],
        &["*=zstd"][..],
    ] {
        let mut options = WriterOptions::default();
        for s in settings {
            options.set_compression(s).unwrap();
        }
        python_decodes_every_type(&options, &format!("{settings:?}"));
    }
}

fn python_decodes_every_type(options: &WriterOptions, what: &str) {
    let dir = tempdir();
    let path = dir.path().join("every_type.mcap");
    std::fs::write(&path, every_type_recording(options)).unwrap();
    let theirs = python_decode(&path, false);
    let mut ours = Vec::new();
    read_file(&path, |m| {
        ours.push((
            m.channel.topic.clone(),
            m.log_time_ns,
            decode_to_json(&m.channel.type_name, m.data),
        ))
    })
    .unwrap();
    // Chunks of different compressions overlap in time: compare in (log time, topic) order.
    ours.sort_by(|a, b| (a.1, &a.0).cmp(&(b.1, &b.0)));
    let mut their_msgs = theirs["messages"].as_array().unwrap().clone();
    their_msgs.sort_by(|a, b| {
        (a["log_time"].as_u64(), a["topic"].as_str())
            .cmp(&(b["log_time"].as_u64(), b["topic"].as_str()))
    });
    assert_eq!(their_msgs.len(), ours.len(), "{what}: message count");
    assert_eq!(ours.len(), 24, "{what}");
    for (mine, their) in ours.iter().zip(&their_msgs) {
        assert_eq!(mine.0, their["topic"].as_str().unwrap(), "{what}");
        assert_eq!(mine.1, their["log_time"].as_u64().unwrap(), "{what}");
        assert_eq!(
            mine.2, their["value"],
            "{what}: topic {}: fieldcal and mcap-ros2-support disagree",
            mine.0
        );
    }
    // Every type name the trial format uses was declared as rosbag2 does.
    for (topic, t) in theirs["topics"].as_object().unwrap() {
        assert_eq!(t["count"], 3, "{what}: {topic}");
        assert!(
            t["type"].as_str().unwrap().contains("/msg/"),
            "{what}: {topic}"
        );
    }
}

#[test]
fn python_decodes_simulated_trials_with_the_same_counts_and_values() {
    let dir = tempdir();
    let laser = dir.path().join("laser.mcap");
    let odo = dir.path().join("odo.mcap");
    let (code, _, err) = run_fieldcal(&[
        "simulate",
        "laser_box",
        "--seed",
        "5",
        "--out",
        laser.to_str().unwrap(),
        "--effect",
        "mount_yaw:yaw_deg=0.4",
    ]);
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = run_fieldcal(&[
        "simulate",
        "odometry_runs",
        "--seed",
        "5",
        "--out",
        odo.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    // Laser trial: every value.
    let theirs = python_decode(&laser, false);
    let mut n = 0;
    let their_msgs = theirs["messages"].as_array().unwrap();
    read_file(&laser, |m| {
        assert_eq!(
            decode_to_json(&m.channel.type_name, m.data),
            their_msgs[n]["value"],
            "message {n} on {}",
            m.channel.topic
        );
        n += 1;
    })
    .unwrap();
    assert_eq!(n, their_msgs.len());
    // Odometry trial: counts per topic.
    let theirs = python_decode(&odo, true);
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    read_file(&odo, |m| {
        *counts.entry(m.channel.topic.clone()).or_default() += 1
    })
    .unwrap();
    for (topic, t) in theirs["topics"].as_object().unwrap() {
        assert_eq!(counts[topic], t["count"].as_u64().unwrap(), "{topic}");
    }
    assert_eq!(counts.len(), theirs["topics"].as_object().unwrap().len());
}

#[test]
fn reads_a_real_rosbag2_recording() {
    let path = shared_dir().join("interop/nav2_turtlebot.mcap");
    let bytes = std::fs::read(&path).unwrap();
    let mut odom = Vec::new();
    let mut tf = 0;
    let contents = read_bytes(&bytes, |m| match m.channel.topic.as_str() {
        "/odom" => {
            odom.push(Odometry::from_cdr(m.data, "/odom").expect("rosbag2 odometry decodes"))
        }
        "/tf" | "/tf_static" => {
            TfMessage::from_cdr(m.data, &m.channel.topic).expect("rosbag2 tf decodes");
            tf += 1;
        }
        _ => {}
    })
    .unwrap();
    assert!(contents.report.is_intact(), "{:?}", contents.report);
    assert_eq!(contents.report.profile, "ros2");
    assert_eq!(odom.len(), 2639, "/odom count");
    assert_eq!(tf, 5422 + 1);
    assert_eq!(
        (
            odom[0].header.frame_id.as_str(),
            odom[0].child_frame_id.as_str()
        ),
        ("odom", "base_link")
    );
    // Values agree with the independent decoder, message by message.
    let theirs = python_decode(&path, false);
    let their_odom: Vec<&serde_json::Value> = theirs["messages"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|m| m["topic"] == "/odom")
        .collect();
    assert_eq!(their_odom.len(), odom.len());
    for (mine, their) in odom.iter().zip(their_odom) {
        assert_eq!(serde_json::to_value(mine).unwrap(), their["value"]);
    }
    let first = &odom[0];
    assert_eq!(
        (first.header.stamp.sec, first.header.stamp.nanosec),
        (928, 800_000_000)
    );
    assert!((first.pose.pose.position.x - -2.8019166340612314).abs() < 1e-15);
}
