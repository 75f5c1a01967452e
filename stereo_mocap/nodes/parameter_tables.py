"""The README's node parameter tables, made from the config dataclasses' tunable metadata.

``NODE_CONFIGS`` says which configs each node declares (``test_parameter_docs`` checks it
against the nodes themselves); ``readme_tables()`` is the markdown between the README's
``<!-- parameters -->`` markers, so the tables cannot drift from the code:

    python -m stereo_mocap.nodes.parameter_tables README.md   # rewrite the tables in place
"""

import sys
from pathlib import Path

from stereo_mocap.core.skeleton.config import SkeletonTrackerConfig
from stereo_mocap.core.sync import HintGateConfig
from stereo_mocap.core.tracking.lk_tracker import TrackerConfig
from stereo_mocap.core.tunables import Tunable, tunables
from stereo_mocap.nodes.lk_tracker import LkTrackerSettings
from stereo_mocap.nodes.parameters import LogSettings
from stereo_mocap.nodes.recorder import RecorderSettings
from stereo_mocap.nodes.skeleton_solver import SolverSettings
from stereo_mocap.nodes.stereo_source_settings import StereoSourceSettings
from stereo_mocap.nodes.triangulator import SKELETON_PREFIX, TriangulatorSettings

#: Per node, the (config, prefix) pairs it declares, in the order of its tables.
NODE_CONFIGS = {
    'stereo_source': ((StereoSourceSettings, ''), (LogSettings, '')),
    'lk_tracker': ((LkTrackerSettings, ''), (HintGateConfig, ''), (TrackerConfig, ''),
                   (LogSettings, '')),
    'triangulator': ((TriangulatorSettings, ''), (LogSettings, ''),
                     (SkeletonTrackerConfig, SKELETON_PREFIX)),
    'skeleton_solver': ((SolverSettings, ''), (LogSettings, '')),
    'recorder': ((RecorderSettings, ''),),
}
BEGIN, END = '<!-- parameters: made by stereo_mocap.nodes.parameter_tables -->', \
    '<!-- parameters: end -->'


def node_parameters(node: str) -> list[Tunable]:
    """Every parameter a node declares (its ``NODE_CONFIGS``), in table order."""
    return [item for config, prefix in NODE_CONFIGS[node] for item in tunables(config, prefix)]


def _value(value) -> str:
    if isinstance(value, bool):
        return f'`{str(value).lower()}`'
    if value == ():
        return 'unset'
    if isinstance(value, tuple):
        return '`[' + ', '.join(f'{v:g}' if isinstance(v, float) else str(v)
                                for v in value) + ']`'
    if isinstance(value, str):
        return f'`{value}`' if value else "`''`"
    return f'`{value!r}`'


def _row(item: Tunable) -> str:
    meaning = item.meaning().replace('|', '\\|')
    allowed = 'true, false' if isinstance(item.default, bool) else item.allowed
    return f'| `{item.name}` | {_value(item.default)} | {allowed} | {meaning} |'


def _table(items: list[Tunable]) -> list[str]:
    return ['| parameter | default | allowed | meaning |', '|---|---|---|---|',
            *(_row(item) for item in items)]


def readme_tables() -> str:
    """The markdown of every node's parameter table (the skeleton tracker's folded away)."""
    out = [BEGIN]
    for node, configs in NODE_CONFIGS.items():
        out += ['', f'#### {node}', '']
        main, folded = [], []
        for config, prefix in configs:
            items = tunables(config, prefix)
            if config is SkeletonTrackerConfig:
                folded = items
                continue
            main += items
        out += _table(main)
        if folded:
            out += ['', f'<details><summary>{len(folded)} <code>skeleton.*</code> parameters '
                    f'(the skeleton tracker): every <code>SkeletonTrackerConfig</code> field '
                    f'and its parts\'</summary>', '', *_table(folded), '', '</details>']
    return '\n'.join(out + ['', END])


def rewrite(readme: Path) -> bool:
    """Put ``readme_tables()`` between the README's markers; True if the file changed."""
    text = readme.read_text()
    start, end = text.index(BEGIN), text.index(END) + len(END)
    new = text[:start] + readme_tables() + text[end:]
    if new != text:
        readme.write_text(new)
    return new != text


if __name__ == '__main__':
    path = Path(sys.argv[1] if len(sys.argv) > 1 else 'README.md')
    print(f'{path}: {"rewritten" if rewrite(path) else "already up to date"}')
