"""package.xml resolves with rosdep; what has no rosdep key comes from the pip extras.

rosdep resolves a key either as a ROS package of the distribution (ros/rosdistro
``jazzy/distribution.yaml``, the repository's ``release: packages:`` list) or as a system key
(ros/rosdistro ``rosdep/python.yaml`` and ``rosdep/base.yaml``). No network here, so the keys
were looked up in those files once and are listed below with their source; a key added to
package.xml must be added here after checking it resolves (``rosdep resolve KEY``).
"""
import ast
import xml.etree.ElementTree as ET

# key -> where rosdep finds it (ros/rosdistro, checked against the 2025 files)
ROSDEP_KEYS = {
    'rclpy': 'jazzy/distribution.yaml, repository rclpy',
    'rcl_interfaces': 'jazzy/distribution.yaml, repository rcl_interfaces',
    'lifecycle_msgs': 'jazzy/distribution.yaml, repository rcl_interfaces',
    'builtin_interfaces': 'jazzy/distribution.yaml, repository rcl_interfaces',
    'rosgraph_msgs': 'jazzy/distribution.yaml, repository rcl_interfaces',
    'std_msgs': 'jazzy/distribution.yaml, repository common_interfaces',
    'sensor_msgs': 'jazzy/distribution.yaml, repository common_interfaces',
    'nav_msgs': 'jazzy/distribution.yaml, repository common_interfaces',
    'geometry_msgs': 'jazzy/distribution.yaml, repository common_interfaces',
    'diagnostic_msgs': 'jazzy/distribution.yaml, repository common_interfaces',
    'visualization_msgs': 'jazzy/distribution.yaml, repository common_interfaces',
    'launch': 'jazzy/distribution.yaml, repository launch',
    'launch_ros': 'jazzy/distribution.yaml, repository launch_ros',
    'ament_index_python': 'jazzy/distribution.yaml, repository ament_index',
    'python3-numpy': 'rosdep/python.yaml (debian/ubuntu: python3-numpy)',
    'python3-scipy': 'rosdep/python.yaml (debian/ubuntu: python3-scipy)',
    'python3-opencv': 'rosdep/python.yaml (debian/ubuntu: python3-opencv)',
    'python3-yaml': 'rosdep/python.yaml (debian/ubuntu: python3-yaml)',
    'python3-pil': 'rosdep/python.yaml (debian/ubuntu: python3-pil)',
    'python3-pytest': 'rosdep/python.yaml (debian/ubuntu: python3-pytest)',
    'python3-hypothesis': 'rosdep/python.yaml (debian/ubuntu: python3-hypothesis)',
    'python3-flake8': 'rosdep/python.yaml (debian/ubuntu: python3-flake8)',
    'python3-psutil': 'rosdep/python.yaml (debian/ubuntu: python3-psutil)',
}
# Looked up and not in rosdep's database (python3-pytorch-pip is an end-of-life alias).
NOT_ROSDEP_KEYS = ('python3-peft-pip', 'python3-mcap-pip', 'python3-rosbags-pip',
                   'python3-torch', 'python3-trl-pip', 'python3-accelerate-pip',
                   'python3-safetensors-pip')
# What the node imports from ROS, with the key that provides it.
ROS_IMPORTS = {'rclpy': 'rclpy', 'rcl_interfaces': 'rcl_interfaces',
               'lifecycle_msgs': 'lifecycle_msgs', 'builtin_interfaces': 'builtin_interfaces',
               'std_msgs': 'std_msgs', 'sensor_msgs': 'sensor_msgs', 'nav_msgs': 'nav_msgs',
               'geometry_msgs': 'geometry_msgs', 'diagnostic_msgs': 'diagnostic_msgs',
               'visualization_msgs': 'visualization_msgs', 'rosgraph_msgs': 'rosgraph_msgs'}


def _dependencies(repo_root):
    root = ET.parse(repo_root / 'package.xml').getroot()
    deps = {}
    for element in root:
        if element.tag.endswith('depend'):
            deps.setdefault(element.tag, []).append(element.text.strip())
    return deps


def _extras(repo_root):
    tree = ast.parse((repo_root / 'setup.py').read_text())
    scope = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name) \
                and node.targets[0].id in ('OPENCV', 'EXTRAS'):
            exec(compile(ast.Module(body=[node], type_ignores=[]), 'setup.py', 'exec'), scope)
    call = next(n for n in ast.walk(tree) if isinstance(n, ast.Call)
                and getattr(n.func, 'id', '') == 'setup')
    install = next(k.value for k in call.keywords if k.arg == 'install_requires')
    return scope['EXTRAS'], [e.value for e in install.elts]


def test_every_package_xml_key_resolves_in_rosdep(repo_root):
    deps = _dependencies(repo_root)
    keys = [k for values in deps.values() for k in values]
    unknown = [k for k in keys if k not in ROSDEP_KEYS]
    assert not unknown, f'not known rosdep keys: {unknown}'
    assert not set(keys) & set(NOT_ROSDEP_KEYS)
    assert len(keys) == len(set(keys)), 'a key is declared twice'
    assert 'python3-psutil' in deps['test_depend']  # the tests measure memory with it
    # The launch file's and the node's imports are declared.
    for key in ('launch', 'launch_ros', 'ament_index_python', *ROS_IMPORTS.values()):
        assert key in deps['exec_depend'], key


def test_node_imports_are_declared(repo_root):
    imported = set()
    paths = sorted(str(p.relative_to(repo_root))
                   for p in (repo_root / 'offroad_vla_planner').glob('node_*.py'))
    for path in ('offroad_vla_planner/planner_node.py', 'offroad_vla_planner/messages.py',
                 'offroad_vla_training/evaluation/replay.py', *paths):
        for node in ast.walk(ast.parse((repo_root / path).read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                imported.add(node.module.split('.')[0])
            elif isinstance(node, ast.Import):
                imported.update(a.name.split('.')[0] for a in node.names)
    declared = set(_dependencies(repo_root)['exec_depend'])
    missing = {m for m in imported if m in ROS_IMPORTS and ROS_IMPORTS[m] not in declared}
    assert not missing


def test_what_has_no_rosdep_key_is_in_the_pip_extras_and_opencv_is_not_required(repo_root):
    extras, install_requires = _extras(repo_root)
    names = {req.split('>')[0].split('<')[0].split('=')[0].split('[')[0]
             for reqs in extras.values() for req in reqs}
    for package in ('torch', 'transformers', 'peft', 'safetensors', 'accelerate', 'trl',
                    'rosbags', 'mcap', 'psutil'):
        assert package in names, package
    # apt's python3-opencv is invisible to pip: a pip requirement would add a second cv2.
    assert not any('opencv' in req for req in install_requires), install_requires
    assert any('opencv' in req for req in extras['ros']) and extras['opencv']
    for extra in ('inference', 'training', 'data'):  # what the apt path installs
        assert not any('opencv' in req for req in extras[extra]), extra
    readme = (repo_root / 'README.md').read_text()
    assert 'rosdep install' in readme and 'python3-opencv' in readme
