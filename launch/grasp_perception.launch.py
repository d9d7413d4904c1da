"""
Launch grasp_perception_node with the installed (or a given) parameters file.

ros2 launch grasp_perception grasp_perception.launch.py namespace:=camera \
    params_file:=/path/to/params.yaml color_topic:=color/image_raw

The parameters file is read here and passed to the node as values, so it applies
whatever namespace the node runs in (a ``grasp_perception_node:`` key in a file
given with ``--params-file`` only matches a node in the root namespace).
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
import yaml

NODE_NAME = 'grasp_perception_node'


def _flatten(data, prefix=''):
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f'{prefix}{key}.'))
        else:
            out[f'{prefix}{key}'] = value
    return out


def _parameters(path):
    """Flat parameter values of the node's section(s) of a ROS params file."""
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    values = {}
    for key, section in data.items():
        if key in ('/**', '/*') or str(key).rsplit('/', 1)[-1] == NODE_NAME:
            values.update(_flatten((section or {}).get('ros__parameters', {})))
    return values


def _node(context):
    def arg(name):
        return LaunchConfiguration(name).perform(context)

    return [Node(
        package='grasp_perception', executable='grasp_perception_node', name=NODE_NAME,
        namespace=arg('namespace'), output='screen', emulate_tty=True,
        parameters=[_parameters(arg('params_file'))],
        remappings=[('color/image_raw', arg('color_topic')),
                    ('aligned_depth_to_color/image_raw', arg('depth_topic')),
                    ('color/camera_info', arg('camera_info_topic'))])]


def generate_launch_description():
    """Declare the arguments and the node."""
    share = get_package_share_directory('grasp_perception')
    return LaunchDescription([
        DeclareLaunchArgument('namespace', default_value='camera',
                              description='Namespace of the node (realsense-ros camera name).'),
        DeclareLaunchArgument('params_file',
                              default_value=os.path.join(share, 'config', 'params.yaml'),
                              description='ROS parameters file of the node.'),
        DeclareLaunchArgument('color_topic', default_value='color/image_raw',
                              description='Colour image topic (relative to the namespace).'),
        DeclareLaunchArgument('depth_topic', default_value='aligned_depth_to_color/image_raw',
                              description='Depth aligned to colour (16UC1 mm or 32FC1 m).'),
        DeclareLaunchArgument('camera_info_topic', default_value='color/camera_info',
                              description='Colour camera_info topic.'),
        OpaqueFunction(function=_node),
    ])
