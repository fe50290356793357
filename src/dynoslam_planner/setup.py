from setuptools import find_packages, setup

package_name = 'dynoslam_planner'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={package_name: ['config/*.yaml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='DynoSLAM maintainers',
    maintainer_email='maintainers@dynoslam.org',
    description='CasADi model-predictive planner that avoids predicted pedestrian distributions.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'mpc_planner = dynoslam_planner.mpc_planner_node:main',
            'custom_planner_example = dynoslam_planner.custom_planner_example:main',
        ]
    },
)
