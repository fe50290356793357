from setuptools import find_packages, setup

package_name = 'dynoslam_predictor'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={
        package_name: ['config/*.yaml', 'weights/*.pt', 'weights/*.json', 'weights/*/*.pt', 'weights/*/*.json']
    },
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='DynoSLAM maintainers',
    maintainer_email='maintainers@dynoslam.org',
    description='Pedestrian motion prediction (CVM, MLP, GAT, stochastic GAT) and the Predict service.',
    license='Apache-2.0',
    entry_points={'console_scripts': ['motion_predictor = dynoslam_predictor.motion_predictor_node:main']},
)
