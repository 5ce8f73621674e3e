from glob import glob

from setuptools import find_packages, setup

package_name = 'flexcart_plant'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='flexcart developers',
    maintainer_email='flexcart@example.org',
    description='The simulated Quanser IP02 + LFJ rig: model core and plant node.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'plant_node = flexcart_plant.plant_node:main',
        ],
    },
)
