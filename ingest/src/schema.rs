//! `ros2msg` schema texts as rosbag2 writes them: the top-level definition, then each
//! dependency after a line of 80 `=` and `MSG: pkg/Type`.
//!
//! Field lines match the ROS 2 interface definitions (Humble and later); comments are omitted.

/// Own definition text and direct dependencies of each type (short `pkg/Type` names).
fn definition(short_name: &str) -> Option<(&'static str, &'static [&'static str])> {
    Some(match short_name {
        "builtin_interfaces/Time" => ("int32 sec\nuint32 nanosec\n", &[]),
        "std_msgs/Header" => ("builtin_interfaces/Time stamp\nstring frame_id\n", &["builtin_interfaces/Time"]),
        "std_msgs/String" => ("string data\n", &[]),
        "geometry_msgs/Vector3" => ("float64 x\nfloat64 y\nfloat64 z\n", &[]),
        "geometry_msgs/Point" => ("float64 x\nfloat64 y\nfloat64 z\n", &[]),
        "geometry_msgs/Quaternion" => ("float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n", &[]),
        "geometry_msgs/Pose" => (
            "Point position\nQuaternion orientation\n",
            &["geometry_msgs/Point", "geometry_msgs/Quaternion"],
        ),
        "geometry_msgs/PoseWithCovariance" => ("Pose pose\nfloat64[36] covariance\n", &["geometry_msgs/Pose"]),
        "geometry_msgs/Twist" => ("Vector3  linear\nVector3  angular\n", &["geometry_msgs/Vector3"]),
        "geometry_msgs/TwistWithCovariance" => ("Twist twist\nfloat64[36] covariance\n", &["geometry_msgs/Twist"]),
        "geometry_msgs/Transform" => (
            "Vector3 translation\nQuaternion rotation\n",
            &["geometry_msgs/Vector3", "geometry_msgs/Quaternion"],
        ),
        "geometry_msgs/TransformStamped" => (
            "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
            &["std_msgs/Header", "geometry_msgs/Transform"],
        ),
        "geometry_msgs/PoseStamped" => ("std_msgs/Header header\nPose pose\n", &["std_msgs/Header", "geometry_msgs/Pose"]),
        "tf2_msgs/TFMessage" => ("geometry_msgs/TransformStamped[] transforms\n", &["geometry_msgs/TransformStamped"]),
        "nav_msgs/Odometry" => (
            "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n",
            &["std_msgs/Header", "geometry_msgs/PoseWithCovariance", "geometry_msgs/TwistWithCovariance"],
        ),
        "sensor_msgs/LaserScan" => (
            "std_msgs/Header header\nfloat32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\nfloat32 time_increment\nfloat32 scan_time\nfloat32 range_min\nfloat32 range_max\nfloat32[] ranges\nfloat32[] intensities\n",
            &["std_msgs/Header"],
        ),
        "sensor_msgs/Imu" => (
            "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n",
            &["std_msgs/Header", "geometry_msgs/Quaternion", "geometry_msgs/Vector3"],
        ),
        "sensor_msgs/CompressedImage" => ("std_msgs/Header header\nstring format\nuint8[] data\n", &["std_msgs/Header"]),
        "sensor_msgs/RegionOfInterest" => (
            "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
            &[],
        ),
        "sensor_msgs/CameraInfo" => (
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9]  k\nfloat64[9]  r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n",
            &["std_msgs/Header", "sensor_msgs/RegionOfInterest"],
        ),
        _ => return None,
    })
}

/// `sensor_msgs/msg/LaserScan` → `sensor_msgs/LaserScan`.
fn short_name(type_name: &str) -> String {
    type_name.replacen("/msg/", "/", 1)
}

/// The full rosbag2-style definition of `type_name` (`pkg/msg/Type`), or `None` if unknown.
pub fn full_definition(type_name: &str) -> Option<String> {
    let top = short_name(type_name);
    let (text, _) = definition(&top)?;
    let mut order: Vec<&'static str> = Vec::new();
    collect(&top, &mut order);
    let mut out = String::from(text);
    for dep in order {
        let (dep_text, _) = definition(dep).expect("dependencies are registered");
        out.push('\n');
        out.push_str(&"=".repeat(80));
        out.push_str("\nMSG: ");
        out.push_str(dep);
        out.push('\n');
        out.push_str(dep_text);
    }
    Some(out)
}

/// Depth-first, field order, each dependency once.
fn collect(name: &str, order: &mut Vec<&'static str>) {
    let (_, deps) = definition(name).expect("registered");
    for &dep in deps {
        if !order.contains(&dep) {
            order.push(dep);
            collect(dep, order);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn odometry_definition_has_every_dependency_once() {
        let text = full_definition("nav_msgs/msg/Odometry").unwrap();
        for dep in [
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/Pose",
            "geometry_msgs/Twist",
        ] {
            assert_eq!(
                text.matches(&format!("MSG: {dep}\n")).count(),
                1,
                "{dep} in\n{text}"
            );
        }
        assert!(text.starts_with("std_msgs/Header header\n"));
        assert!(text.contains(&format!("\n{}\nMSG: ", "=".repeat(80))));
    }

    #[test]
    fn unknown_type_has_no_definition() {
        assert!(full_definition("foo_msgs/msg/Bar").is_none());
    }
}
