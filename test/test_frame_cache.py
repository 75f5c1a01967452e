"""core.scene.frame_cache: a rendered scene kept on disk, keyed by the scene and the code."""

import numpy as np
import pytest

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.scene import frame_cache
from stereo_mocap.core.scene.frame_cache import progress_bar, rendered_frames, scene_key
from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene


def _scene(**overrides) -> SyntheticStereoScene:
    fields = {'motion': 'arm_wave', 'duration_s': 0.4, 'fps': 10.0, **overrides}
    return SyntheticStereoScene(SceneConfig(**fields))


def test_cached_frames_are_the_rendered_frames_and_a_second_call_renders_nothing(tmp_path):
    scene = _scene()
    calls = []
    frames, cached = rendered_frames(scene, tmp_path, progress=lambda *a: calls.append(a))
    assert not cached and calls == [(k, 4) for k in range(1, 5)]
    again, cached = rendered_frames(scene, tmp_path, progress=lambda *a: calls.append(a))
    assert cached and len(calls) == 4 and again.entry == frames.entry
    assert len(again) == scene.num_frames == 4
    for index in range(scene.num_frames):
        fresh, stored = scene.frame(index), again[index]
        assert np.array_equal(stored.left_image, fresh.left_image)
        assert np.array_equal(stored.right_image, fresh.right_image)
        assert stored.truth.frame_index == index and stored.truth.stamp_s == fresh.truth.stamp_s
        for name in ('joints_world', 'pixels_left', 'visible_right', 'local_rotations'):
            assert np.array_equal(getattr(stored.truth, name), getattr(fresh.truth, name),
                                  equal_nan=True), name
    # Complete entries only: the temporary folder is gone.
    assert [path.name for path in tmp_path.iterdir()] == [frames.entry.name]


def test_the_key_follows_every_scene_parameter_and_the_code(monkeypatch, tmp_path):
    base = scene_key(_scene())
    assert scene_key(_scene()) == base
    assert len({base, scene_key(_scene(seed=1)), scene_key(_scene(fps=12.0)),
                scene_key(_scene(width=320, height=240))}) == 4
    code = tmp_path / 'renderer.py'
    code.write_text('x = 1\n')
    monkeypatch.setattr(frame_cache, 'CODE_PATHS', (code,))
    before = scene_key(_scene())
    code.write_text('x = 2\n')
    assert scene_key(_scene()) != before


def test_the_least_recently_used_entries_go_when_the_cache_is_full(tmp_path):
    first, _ = rendered_frames(_scene(seed=1), tmp_path)
    size = sum(path.stat().st_size for path in first.entry.iterdir())
    second, _ = rendered_frames(_scene(seed=2), tmp_path, max_bytes=int(1.5 * size))
    assert not first.entry.exists() and second.entry.is_dir()


def test_an_unwritable_cache_is_a_clear_error(tmp_path):
    blocked = tmp_path / 'file'
    blocked.write_text('not a folder')
    with pytest.raises(StereoMocapError, match='cannot be written.*STEREO_MOCAP_CACHE_DIR'):
        rendered_frames(_scene(), blocked / 'cache')


def test_progress_bar():
    assert progress_bar(15, 30, started=0.0, width=10).startswith('[#####.....] 15/30 frames')
