"""Start ``depth_node`` with the packaged parameters file.

    ros2 launch freeomnimvs_ros depth_node.launch.py
    ros2 launch freeomnimvs_ros depth_node.launch.py params_file:=/path/robot.yaml use_sim_time:=true

Arguments: ``params_file`` (default: the installed ``config/depth_node.yaml``;
copy it, set ``rig_calibration`` and the topics of your rig), ``use_sim_time``
(``true`` when replaying a bag with ``omni_bag play --clock``) and
``log_level``. Every node parameter is in the parameters file; the node's
topics are absolute, so ``remappings`` or the ``image_topics`` parameter move
them.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

PACKAGE = "freeomnimvs_ros"


def generate_launch_description() -> LaunchDescription:
    arguments = [
        DeclareLaunchArgument(
            "params_file",
            default_value=PathJoinSubstitution([FindPackageShare(PACKAGE), "config", "depth_node.yaml"]),
            description="YAML parameters file of depth_node (ros__parameters under '/**' or 'depth_node')",
        ),
        DeclareLaunchArgument(
            "use_sim_time", default_value="false",
            description="true: use /clock (bag replay with --clock) for the node's clock",
        ),
        DeclareLaunchArgument(
            "log_level", default_value="info", description="logger level: debug, info, warn, error or fatal",
        ),
    ]
    depth_node = Node(
        package=PACKAGE,
        executable="depth_node",
        name="depth_node",
        output="screen",
        emulate_tty=True,
        parameters=[
            LaunchConfiguration("params_file"),
            {"use_sim_time": ParameterValue(LaunchConfiguration("use_sim_time"), value_type=bool)},
        ],
        arguments=["--ros-args", "--log-level", LaunchConfiguration("log_level")],
    )
    return LaunchDescription([*arguments, depth_node])
