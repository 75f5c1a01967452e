"""Bad static configuration stops a node at start-up with one clear line and exit status 1."""

import subprocess
import sys
from pathlib import Path

import pytest

from stereo_mocap.ros.graph import local_ros_environment, pick_domain_id

REPO_ROOT = Path(__file__).resolve().parents[1]


def _start(tmp_path, *ros_args: str, node: str = 'lk_tracker') -> tuple[int, str]:
    env = local_ros_environment(tmp_path, pick_domain_id())
    result = subprocess.run(
        [sys.executable, '-m', f'stereo_mocap.nodes.{node}', '--ros-args', *ros_args],
        cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=60)
    return result.returncode, result.stdout + result.stderr


def test_a_misspelled_parameter_names_the_nearest_one(tmp_path):
    code, output = _start(tmp_path, '-p', 'pyramid_level:=2')
    assert code == 1, output
    assert ("[FATAL]" in output and "no parameter 'pyramid_level' (did you mean "
            "'pyramid_levels'?)" in output), output
    # The fatal line is the last: no shutdown summaries of a node that never ran.
    assert output.strip().splitlines()[-1].startswith('[FATAL]'), output


def test_the_removed_reconstruction_model_is_an_unknown_parameter(tmp_path):
    # The triangulator had model:=skeleton|points until the per-joint reconstruction was
    # removed: asking for it must stop the node, not run the skeleton tracker silently.
    code, output = _start(tmp_path, '-p', 'model:=points', node='triangulator')
    assert code == 1, output
    assert '[FATAL]' in output and "triangulator has no parameter 'model'" in output, output
    assert 'Traceback' not in output, output


def test_a_misspelled_parameter_in_a_params_file_fails_too(tmp_path):
    params = tmp_path / 'params.yaml'
    params.write_text('lk_tracker:\n  ros__parameters:\n    window_pix: 15\n')
    code, output = _start(tmp_path, '--params-file', str(params))
    assert code == 1, output
    assert "no parameter 'window_pix' (did you mean 'window_px'?)" in output, output


@pytest.mark.parametrize('content', [None, 'lk_tracker: [unclosed\n'])
def test_a_missing_or_malformed_params_file_is_one_line_not_a_traceback(tmp_path, content):
    params = tmp_path / 'params.yaml'
    if content is not None:
        params.write_text(content)
    code, output = _start(tmp_path, '--params-file', str(params))
    assert code == 1, output
    assert '[FATAL]' in output and 'cannot start' in output and str(params) in output, output
    assert 'Traceback' not in output, output


def test_an_unknown_image_transport_is_one_line_and_exit_1(tmp_path):
    code, output = _start(tmp_path, '-p', 'image_transport:=theora')
    assert code == 1, output
    assert ("[FATAL]" in output and "image_transport:='theora' is not one of raw, compressed"
            in output), output
    assert 'Traceback' not in output, output
