from glob import glob

from setuptools import find_packages, setup

package_name = 'gsdrive_sim'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    # The rasterizer's C++ sources are compiled on first use: they must be installed too.
    package_data={'gsdrive_sim': ['core/render/csrc/*']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/launch', glob('launch/*.py')),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='GSDrive-ROS developers',
    maintainer_email='gsdrive@example.com',
    description=(
        'GSDrive simulator: 3D Gaussian Splatting street scenes rendered to six cameras, '
        'driving dynamics, rewards, probing, and the sim node.'
    ),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'sim_node = gsdrive_sim.ros.sim_node:main',
        ],
    },
)
