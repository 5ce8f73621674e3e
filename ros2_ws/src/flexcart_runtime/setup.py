from setuptools import find_packages, setup

package_name = 'flexcart_runtime'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='flexcart developers',
    maintainer_email='flexcart@example.org',
    description='Node runtime shared by the flexcart nodes (entry, executor, parameters, logs).',
    license='Apache-2.0',
    tests_require=['pytest'],
)
