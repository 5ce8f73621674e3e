from setuptools import find_packages, setup

package_name = 'flexcart_plant'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        # The executable is a plain script (see bin/plant_node), where `ros2 run` looks for it.
        ('lib/' + package_name, ['bin/plant_node']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='flexcart developers',
    maintainer_email='flexcart@example.org',
    description='The simulated Quanser IP02 + LFJ rig: the plant node.',
    license='Apache-2.0',
    tests_require=['pytest'],
)
