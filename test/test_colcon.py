"""The ROS workflow: ``colcon build`` of the package, then the lookup ``ros2 run`` does.

No ros2 CLI exists as wheels (DESIGN.md section 8), so the test does what ``ros2 run
offroad_vla_planner planner_node`` does after ``source install/setup.bash``: find the package
prefix through the ament index, walk ``<prefix>/lib/offroad_vla_planner`` for an executable
named ``planner_node`` and run it with the remaining arguments.
"""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = 'offroad_vla_planner'
# What setup.py needs to build and install the package (the rest of the repo is tests/tools).
PACKAGE_FILES = ('setup.py', 'setup.cfg', 'package.xml', 'README.md', 'resource', 'config',
                 'launch', 'offroad_vla_planner', 'offroad_vla_training')

# Run by the sourced interpreter: the ros2-run lookup, then exec the executable like ros2 run.
LOOKUP = r'''
import json, os, sys
from ament_index_python.packages import get_package_prefix, get_package_share_directory
import offroad_vla_planner
prefix = get_package_prefix(sys.argv[1])
found = []
for root, _, files in os.walk(os.path.join(prefix, 'lib', sys.argv[1])):
    for name in files:
        path = os.path.join(root, name)
        if name == sys.argv[2] and os.access(path, os.X_OK):
            found.append(path)
print(json.dumps({'prefix': prefix, 'share': get_package_share_directory(sys.argv[1]),
                  'executables': found, 'module': offroad_vla_planner.__file__}), flush=True)
if len(found) != 1:
    sys.exit(3)
os.execv(found[0], [found[0]] + [a.replace('@SHARE@', get_package_share_directory(sys.argv[1]))
                                 for a in sys.argv[3:]])
'''


@pytest.mark.ros
@pytest.mark.slow
def test_colcon_install_space_runs_planner_node_like_ros2_run(repo_root, tmp_path, ros_env):
    src = tmp_path / 'src' / PACKAGE
    src.mkdir(parents=True)
    for name in PACKAGE_FILES:
        source = repo_root / name
        if source.is_dir():
            shutil.copytree(source, src / name,
                            ignore=shutil.ignore_patterns('__pycache__', '*.pyc'))
        else:
            shutil.copy2(source, src / name)
    colcon = Path(sys.executable).parent / 'colcon'
    env = dict(ros_env)
    env.pop('AMENT_PREFIX_PATH', None)
    build = subprocess.run(
        [str(colcon), '--log-base', str(tmp_path / 'log'), 'build',
         '--base-paths', str(tmp_path / 'src'), '--build-base', str(tmp_path / 'build'),
         '--install-base', str(tmp_path / 'install')],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    install = tmp_path / 'install'
    assert (install / 'setup.bash').is_file()

    missing = str(tmp_path / 'no_such_model')
    script = (f'source {install}/setup.bash && exec {sys.executable} -c "$LOOKUP" {PACKAGE} '
              f'planner_node --ros-args --params-file @SHARE@/config/planner.yaml '
              f'-p model:={missing}')
    run = subprocess.run(['bash', '-c', script], env={**env, 'LOOKUP': LOOKUP}, cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    out = run.stdout + run.stderr
    info = json.loads(run.stdout.splitlines()[0])
    assert info['prefix'] == str(install / PACKAGE)
    assert info['executables'] == [str(install / PACKAGE / 'lib' / PACKAGE / 'planner_node')]
    # The installed copy is imported, not the source tree.
    assert info['module'].startswith(str(install / PACKAGE))
    assert (Path(info['share']) / 'launch' / 'planner.launch.py').is_file()
    # The executable ran the node: it read the installed parameters file, tried the model
    # and failed at start with one message naming it.
    assert run.returncode == 1, out
    assert f"cannot load model '{missing}'" in out
    assert 'Traceback' not in out
    assert os.access(info['executables'][0], os.X_OK)
