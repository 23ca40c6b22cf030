from glob import glob

from setuptools import find_packages, setup

package_name = 'gsdrive_policy'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/launch', glob('launch/*.py')),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        # The default policy (`policy_node` loads it when no checkpoint is given).
        ('share/' + package_name + '/models', glob('models/*.pt') + glob('models/*.sha256')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='GSDrive-ROS developers',
    maintainer_email='gsdrive@example.com',
    description=(
        'GSDrive policy: lift-splat BEV, OT-guided flow-matching multi-mode trajectory '
        'head with CFG, anchor-logit and residual action heads, and the policy node.'
    ),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'policy_node = gsdrive_policy.ros.policy_node:main',
        ],
    },
)
