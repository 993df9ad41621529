//! The complete ROS 2 message definitions (ros2msg, concatenated the way rosbag2 stores them) of
//! the types depth-camera bags carry most, for bags recorded before rosbag2 stored definitions
//! (Humble and older `.db3`). Generated from rosbags' ROS 2 Humble type store by
//! `tests/fixtures/bags/make_bags.py --defs`; the definitions are those of ROS 2's
//! common_interfaces, rcl_interfaces and geometry2 packages (Apache-2.0), comments stripped.

macro_rules! bundled {
    ($($name:literal),* $(,)?) => {
        /// (type name, complete definition) for every bundled type.
        pub static BUNDLED: &[(&str, &str)] = &[$(($name, include_str!(concat!("defs/", $name, ".msg")))),*];
    };
}

bundled!(
    "builtin_interfaces/msg/Duration",
    "builtin_interfaces/msg/Time",
    "geometry_msgs/msg/Accel",
    "geometry_msgs/msg/AccelStamped",
    "geometry_msgs/msg/Point",
    "geometry_msgs/msg/PointStamped",
    "geometry_msgs/msg/Pose",
    "geometry_msgs/msg/PoseArray",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovariance",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/Quaternion",
    "geometry_msgs/msg/QuaternionStamped",
    "geometry_msgs/msg/Transform",
    "geometry_msgs/msg/TransformStamped",
    "geometry_msgs/msg/Twist",
    "geometry_msgs/msg/TwistStamped",
    "geometry_msgs/msg/TwistWithCovariance",
    "geometry_msgs/msg/TwistWithCovarianceStamped",
    "geometry_msgs/msg/Vector3",
    "geometry_msgs/msg/Vector3Stamped",
    "geometry_msgs/msg/Wrench",
    "geometry_msgs/msg/WrenchStamped",
    "nav_msgs/msg/Odometry",
    "nav_msgs/msg/Path",
    "rosgraph_msgs/msg/Clock",
    "sensor_msgs/msg/CameraInfo",
    "sensor_msgs/msg/CompressedImage",
    "sensor_msgs/msg/FluidPressure",
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/Imu",
    "sensor_msgs/msg/JointState",
    "sensor_msgs/msg/LaserScan",
    "sensor_msgs/msg/MagneticField",
    "sensor_msgs/msg/NavSatFix",
    "sensor_msgs/msg/NavSatStatus",
    "sensor_msgs/msg/PointCloud2",
    "sensor_msgs/msg/PointField",
    "sensor_msgs/msg/Range",
    "sensor_msgs/msg/RegionOfInterest",
    "sensor_msgs/msg/Temperature",
    "std_msgs/msg/Bool",
    "std_msgs/msg/ColorRGBA",
    "std_msgs/msg/Empty",
    "std_msgs/msg/Float32",
    "std_msgs/msg/Float64",
    "std_msgs/msg/Header",
    "std_msgs/msg/Int32",
    "std_msgs/msg/Int64",
    "std_msgs/msg/String",
    "std_msgs/msg/UInt16",
    "std_msgs/msg/UInt32",
    "std_msgs/msg/UInt8",
    "stereo_msgs/msg/DisparityImage",
    "tf2_msgs/msg/TFMessage",
);

/// The bundled complete definition of `type_name` (`pkg/msg/Type`; `pkg/Type` also matches).
pub fn definition(type_name: &str) -> Option<&'static str> {
    let full = match type_name.split('/').collect::<Vec<_>>().as_slice() {
        [pkg, name] => format!("{pkg}/msg/{name}"),
        _ => type_name.to_string(),
    };
    BUNDLED
        .iter()
        .find(|(name, _)| *name == full)
        .map(|(_, text)| *text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_camera_types_are_bundled_with_their_dependencies() {
        let image = definition("sensor_msgs/msg/Image").expect("Image");
        assert!(image.starts_with("std_msgs/Header header\n"), "{image}");
        assert!(
            image.contains("\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"),
            "{image}"
        );
        let info = definition("sensor_msgs/CameraInfo").expect("CameraInfo");
        assert!(
            info.contains("float64[9] k") && info.contains("MSG: sensor_msgs/RegionOfInterest"),
            "{info}"
        );
        let tf = definition("tf2_msgs/msg/TFMessage").expect("TFMessage");
        assert!(tf.contains("MSG: geometry_msgs/Quaternion"), "{tf}");
        assert!(definition("my_msgs/msg/Unknown").is_none());
        assert!(BUNDLED.len() >= 50);
    }
}
