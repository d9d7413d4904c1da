"""
ROS 2 interface of grasp_perception: the only sub-package that imports rclpy.

``node`` (grasp_perception_node), ``conversions`` (messages <-> numpy), ``sync``
(colour/depth pairing, newest-frame slot), ``params`` (parameter declarations and
the docs table), ``replay`` (the rosbag2 player), ``testing`` (processes and a client
for tests and benchmarks over real DDS).
"""
