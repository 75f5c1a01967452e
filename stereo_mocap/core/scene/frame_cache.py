"""An on-disk cache of a synthetic scene's rendered frames, keyed by the scene and the code.

Rendering a pair takes 13-50 ms on this project's 2-core machine, so a source that renders on
the fly cannot hold 30 fps beside the graph. ``make demo`` renders its scene ahead instead;
this module keeps what was rendered, so the next run of the same scene starts at once.

Key: the SHA-256 of the scene's ``SceneConfig`` (its repr: every field, the render options
included; a BVH file's size and modification time) and of the code that renders it (the
source files of ``core/scene``, ``core/body``, ``core/geometry`` and ``core/errors.py``, and
the numpy and OpenCV versions). Any change of either renders anew; nothing is ever reused
across code versions.

Entry: a folder ``<root>/<key>/`` with ``left.npy`` and ``right.npy`` ((N, H, W) uint8, the
mono8 images), ``truth.npz`` (the ``GroundTruth`` fields stacked over the N frames) and
``scene.json`` (the config's repr and the frame count, for a person looking at the folder).
It is written into a temporary folder and renamed when complete, so a run that is stopped
while rendering leaves no entry, and two runs rendering the same scene both end with one.
Images are memory-mapped when read: a cached scene costs page cache, not the source's
memory. The cache keeps the most recently used entries up to ``max_bytes`` (default 2 GB)
and removes older ones after each write.

Root: ``$STEREO_MOCAP_CACHE_DIR``, else ``$XDG_CACHE_HOME/stereo_mocap/scenes``, else
``~/.cache/stereo_mocap/scenes``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import fields
from pathlib import Path

import numpy as np

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.scene.synthetic import GroundTruth, StereoFrame, SyntheticStereoScene

_CORE = Path(__file__).resolve().parents[1]
#: The code a rendered frame depends on: its hash is part of every key.
CODE_PATHS = (_CORE / 'scene', _CORE / 'body', _CORE / 'geometry', _CORE / 'errors.py')
#: Cache size above which the least recently used entries are removed, bytes.
DEFAULT_MAX_BYTES = 2 * 1024 ** 3
_TRUTH_FIELDS = tuple(f.name for f in fields(GroundTruth))
_SCALAR_FIELDS = ('frame_index', 'stamp_s')

#: ``progress(frames done, frames in the scene)``, called after each rendered frame.
Progress = Callable[[int, int], None]


def default_cache_dir() -> Path:
    """The cache root (see the module docstring for the environment variables)."""
    if os.environ.get('STEREO_MOCAP_CACHE_DIR'):
        return Path(os.environ['STEREO_MOCAP_CACHE_DIR'])
    base = os.environ.get('XDG_CACHE_HOME') or Path.home() / '.cache'
    return Path(base) / 'stereo_mocap' / 'scenes'


def code_version() -> str:
    """SHA-256 (hex) of the rendering code's source files and the numpy / OpenCV versions."""
    import cv2

    digest = hashlib.sha256(f'numpy {np.__version__} opencv {cv2.__version__}'.encode())
    for root in CODE_PATHS:
        for path in sorted(root.rglob('*.py')) if root.is_dir() else [root]:
            digest.update(str(path.relative_to(root.parent)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def scene_key(scene: SyntheticStereoScene) -> str:
    """The cache key of a scene: its config and the code version (hex, 32 characters)."""
    digest = hashlib.sha256(repr(scene.config).encode())
    if scene.config.bvh_path is not None:
        stat = Path(scene.config.bvh_path).stat()
        digest.update(f'bvh {stat.st_size} {stat.st_mtime_ns}'.encode())
    digest.update(code_version().encode())
    return digest.hexdigest()[:32]


class CachedFrames(Sequence):
    """A rendered scene's frames read from a cache entry; ``frames[i]`` is a ``StereoFrame``.

    The images are views of memory-mapped (N, H, W) uint8 arrays (read-only); the ground
    truth is held in memory.
    """

    def __init__(self, entry: Path):
        try:
            self.left = np.load(entry / 'left.npy', mmap_mode='r')
            self.right = np.load(entry / 'right.npy', mmap_mode='r')
            with np.load(entry / 'truth.npz') as truth:
                self._truth = {name: truth[name] for name in _TRUTH_FIELDS}
        except (OSError, ValueError, KeyError) as error:
            raise StereoMocapError(f'scene cache entry {entry} is unreadable ({error}); '
                                   f'remove it to render the scene again') from None
        self.entry = entry

    def __len__(self) -> int:
        return len(self.left)

    def __getitem__(self, index: int) -> StereoFrame:
        truth = GroundTruth(**{
            name: values[index].item() if name in _SCALAR_FIELDS else values[index]
            for name, values in self._truth.items()})
        return StereoFrame(self.left[index], self.right[index], truth)


def _write_entry(scene: SyntheticStereoScene, folder: Path, progress: Progress | None) -> None:
    """Render every frame of ``scene`` into ``folder`` (images straight to disk)."""
    count, shape = scene.num_frames, (scene.config.height, scene.config.width)
    images = {side: np.lib.format.open_memmap(folder / f'{side}.npy', mode='w+',
                                              dtype=np.uint8, shape=(count, *shape))
              for side in ('left', 'right')}
    truths = []
    for index in range(count):
        frame = scene.frame(index)
        images['left'][index] = frame.left_image
        images['right'][index] = frame.right_image
        truths.append(frame.truth)
        if progress is not None:
            progress(index + 1, count)
    for array in images.values():
        array.flush()
    np.savez(folder / 'truth.npz', **{name: np.stack([getattr(t, name) for t in truths])
                                      for name in _TRUTH_FIELDS})
    (folder / 'scene.json').write_text(json.dumps(
        {'config': repr(scene.config), 'frames': count}, indent=1))


def _evict(root: Path, max_bytes: int, keep: Path) -> None:
    """Remove the least recently used entries until the cache fits ``max_bytes``."""
    entries = []
    for entry in root.iterdir():
        if entry.is_dir() and not entry.name.startswith('.'):
            size = sum(path.stat().st_size for path in entry.iterdir())
            entries.append((entry.stat().st_mtime, size, entry))
    total = sum(size for _, size, _ in entries)
    for _, size, entry in sorted(entries):
        if total <= max_bytes:
            break
        if entry != keep:
            shutil.rmtree(entry, ignore_errors=True)
            total -= size


def rendered_frames(scene: SyntheticStereoScene, cache_dir: Path | None = None,
                    progress: Progress | None = None,
                    max_bytes: int = DEFAULT_MAX_BYTES) -> tuple[CachedFrames, bool]:
    """Every frame of ``scene``, from the cache or rendered into it now.

    Args:
        scene: the scene to render.
        cache_dir: the cache root (None: ``default_cache_dir()``).
        progress: called after each frame rendered (not on a cache hit).
        max_bytes: cache size kept after a write (least recently used entries removed).

    Returns:
        The frames, and whether they came from the cache (False: rendered now).

    Raises:
        StereoMocapError: the cache folder cannot be written, or an entry is unreadable.
    """
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    entry = root / scene_key(scene)
    if entry.is_dir():
        os.utime(entry)   # most recently used: kept longest
        return CachedFrames(entry), True
    try:
        root.mkdir(parents=True, exist_ok=True)
        folder = Path(tempfile.mkdtemp(prefix=f'.{entry.name}-', dir=root))
    except OSError as error:
        raise StereoMocapError(f'scene cache {root} cannot be written ({error}); set '
                               f'STEREO_MOCAP_CACHE_DIR to a writable folder') from None
    try:
        _write_entry(scene, folder, progress)
        try:
            folder.rename(entry)
        except OSError:   # another run completed the same entry first: use that one
            if not entry.is_dir():
                raise
    except OSError as error:
        raise StereoMocapError(f'scene cache {root}: writing {entry.name} failed ({error}); '
                               f'free some disk or set STEREO_MOCAP_CACHE_DIR') from None
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    _evict(root, max_bytes, keep=entry)
    return CachedFrames(entry), False


def progress_bar(done: int, total: int, started: float, width: int = 30) -> str:
    """One line of text: ``[#########.....] 150/300 frames 3.2 s`` (``started``: monotonic)."""
    filled = round(width * done / max(total, 1))
    return (f'[{"#" * filled}{"." * (width - filled)}] {done}/{total} frames '
            f'{time.monotonic() - started:.1f} s')
