//! Message definitions written into the recordings we produce, so that other tools (Foxglove, `ros2 bag`,
//! `rosbag`) can decode them: ROS 2's `ros2msg` text for MCAP schemas, ROS 1's definition text and MD5 for bag
//! connections. Reading never depends on them.

const SEPARATOR: &str = "================================================================================\n";

const ROS2_HEADER: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";
const ROS2_TIME: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";
const ROS1_HEADER: &str = "MSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n";

const IMAGE_FIELDS: &str =
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n";
const ROI: &str = "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n";
const TF_FIELDS: &str = "geometry_msgs/TransformStamped[] transforms\n";
const TRANSFORM_STAMPED: &str =
    "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n";
const TRANSFORM: &str =
    "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n";
const VECTOR3: &str = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n";
const QUATERNION: &str = "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n";

fn camera_info_fields(upper: bool) -> String {
    let [d, k, r, p] = if upper { ["D", "K", "R", "P"] } else { ["d", "k", "r", "p"] };
    format!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] {d}\nfloat64[9] {k}\n\
         float64[9] {r}\nfloat64[12] {p}\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi\n"
    )
}

fn join(parts: &[&str]) -> String {
    parts.join(SEPARATOR)
}

/// The `ros2msg` schema text of a message type we write.
pub(crate) fn ros2_definition(type_name: &str) -> Option<String> {
    Some(match type_name {
        "sensor_msgs/msg/Image" => join(&[IMAGE_FIELDS, ROS2_HEADER, ROS2_TIME]),
        "sensor_msgs/msg/CameraInfo" => join(&[&camera_info_fields(false), ROS2_HEADER, ROS2_TIME, ROI]),
        "tf2_msgs/msg/TFMessage" => {
            join(&[TF_FIELDS, TRANSFORM_STAMPED, ROS2_HEADER, ROS2_TIME, TRANSFORM, VECTOR3, QUATERNION])
        }
        _ => return None,
    })
}

/// The ROS 1 definition text and MD5 sum of a message type we write.
pub(crate) fn ros1_definition(type_name: &str) -> Option<(String, &'static str)> {
    Some(match type_name {
        "sensor_msgs/Image" => (join(&[IMAGE_FIELDS, ROS1_HEADER]), "060021388200f6f0f447d0fcd9c64743"),
        "sensor_msgs/CameraInfo" => {
            (join(&[&camera_info_fields(true), ROS1_HEADER, ROI]), "c9a58c1b0b154e0e6da7578cb991d214")
        }
        "tf2_msgs/TFMessage" => (
            join(&[TF_FIELDS, TRANSFORM_STAMPED, ROS1_HEADER, TRANSFORM, VECTOR3, QUATERNION]),
            "94810edda583a504dfda3829e70d7eec",
        ),
        _ => return None,
    })
}
