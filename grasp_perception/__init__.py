"""grasp_perception: ranked suction grasps from RGB-D images (ROS-free core)."""

__version__ = '0.1.0'
