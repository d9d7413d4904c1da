"""The shipped Fast DDS profile is applied unless the user named one or said no (no ROS)."""
from pathlib import Path

from grasp_perception.ros.transport import apply_default_profile, fastdds_profile_path


def test_profile_is_found_and_applied_only_when_nothing_says_otherwise():
    path = fastdds_profile_path()
    assert path.name == 'fastdds.xml' and '<profiles' in Path(path).read_text()
    env = {}
    assert apply_default_profile(env) == path
    assert env == {'FASTRTPS_DEFAULT_PROFILES_FILE': str(path)}
    for kept in ({'FASTRTPS_DEFAULT_PROFILES_FILE': '/mine.xml'},
                 {'FASTDDS_DEFAULT_PROFILES_FILE': '/mine.xml'},
                 {'GRASP_PERCEPTION_FASTDDS_PROFILE': '0'},
                 {'RMW_IMPLEMENTATION': 'rmw_cyclonedds_cpp'}):
        env = dict(kept)
        assert apply_default_profile(env) is None and env == kept
    env = {'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp'}
    assert apply_default_profile(env) == path
