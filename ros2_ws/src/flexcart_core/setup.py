from setuptools import find_packages, setup

package_name = 'flexcart_core'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    # The rig's parameters (the core's default), next to the modules that read them.
    package_data={package_name: ['config/*.yaml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='flexcart developers',
    maintainer_email='flexcart@example.org',
    description='The pure core of flexcart: physics, quantizers, PD law, spec, stepinfo, scans (no ROS).',
    license='Apache-2.0',
    tests_require=['pytest'],
)
