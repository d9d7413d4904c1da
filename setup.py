"""ament_python / pip set-up of grasp_perception."""
from glob import glob

from setuptools import find_packages, setup

package_name = 'grasp_perception'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + ['config/fastdds.xml']),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='grasp_perception developers',
    maintainer_email='dev@grasp-perception.local',
    description='Ranked suction grasp poses for bin picking from RGB-D images.',
    license='Apache-2.0',
    tests_require=['pytest'],
    python_requires='>=3.10',
    entry_points={
        'console_scripts': [
            'grasp_perception_node = grasp_perception.ros.node:main',
            'grasp-perception = grasp_perception.cli:main',
        ],
    },
)
