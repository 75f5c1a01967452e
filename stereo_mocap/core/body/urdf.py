"""A URDF of the 16-joint skeleton whose revolute joints are exactly the solver's DOF.

``robot_state_publisher`` fed with ``/skeleton/joint_states`` (names ``DOF_NAMES``) and this URDF
shows the person in RViz, with the root pose as the transform world -> ``pelvis``.

Structure (``skeleton_urdf``):

- root link ``pelvis``;
- each joint with DOF is a chain of revolute joints named exactly as in ``DOF_NAMES``, in the
  solver's Euler order, the first one at the skeleton's segment offset from the parent's link,
  the others at zero offset through zero-length intermediate links; axes are the joint's own
  moving axes, so ``R = R_a(t1) @ R_b(t2) @ R_c(t3)`` as in ``body.joint_angles``;
- leaves (head, wrists, ankles) hang from fixed joints ``<leaf>_fixed`` at their offsets.

Link names: ``<prefix><joint>`` for the frame of each of the 16 joints (``JOINT_NAMES``: the
frame whose origin is that marker and whose orientation is the joint's global frame ``G_j``);
``<prefix><joint>_<axis>_link`` for the intermediate frame after that axis's rotation (for
example ``l_shoulder_x_link``, ``l_shoulder_z_link``, then ``l_shoulder``). Only links take the
prefix, so the joint names stay the DOF names whatever the prefix.

Visuals: a sphere at each joint and a cylinder along each segment (in the parent's link), with
a radius in proportion to the body size; no inertia or collision (the model is for display).

Command line: ``python -m stereo_mocap.core.body.urdf --height 1.75 > human.urdf``, or
``--offsets FILE`` with a YAML or JSON file of the 16 rest offsets (a list of 16 [x, y, z] in
``JOINT_NAMES`` order, or a mapping from joint name to [x, y, z], metres, parent frame).
``config/urdf/human.urdf`` is the output for the default 1.75 m skeleton.
"""

import argparse
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import yaml

from stereo_mocap.core.body.joint_angles import JOINT_AXES
from stereo_mocap.core.body.skeleton import (
    DEFAULT_BODY_HEIGHT_M,
    JOINT_NAMES,
    NUM_JOINTS,
    PARENTS,
    SEGMENTS,
    Skeleton,
)
from stereo_mocap.core.errors import StereoMocapError

_AXIS_XYZ = {'x': '1 0 0', 'y': '0 1 0', 'z': '0 0 1'}
# Sphere and cylinder radii as fractions of the leg length (pelvis-hip-knee-ankle, 0.55 H
# for the default proportions): about 3 cm and 2 cm for a 1.75 m person. The leg length comes
# from the offsets alone, so an offsets file and the equivalent height give the same URDF.
_SPHERE_FRACTION = 0.03
_CYLINDER_FRACTION = 0.02
_LEG = ('l_hip', 'l_knee', 'l_ankle')
# Limits: the solver wraps every angle to (-pi, pi]. Effort and velocity are required by the
# URDF schema but mean nothing for a display model.
_LIMIT = {'lower': repr(-math.pi), 'upper': repr(math.pi), 'effort': '1000', 'velocity': '100'}


def _num(value: float) -> str:
    """Decimal text with 10 significant digits (sub-micrometre for a body), no '-0'."""
    text = f'{value:.10g}'
    return '0' if text in ('-0', '0') else text


def _vec(values) -> str:
    return ' '.join(_num(float(v)) for v in values)


def _segment_rpy(direction: np.ndarray) -> tuple[float, float, float]:
    """URDF roll, pitch, yaw (rad) turning a cylinder's z axis onto ``direction``."""
    # R = Rz(yaw) @ Ry(pitch) maps z to (cos yaw sin pitch, sin yaw sin pitch, cos pitch).
    pitch = math.atan2(math.hypot(direction[0], direction[1]), direction[2])
    yaw = math.atan2(direction[1], direction[0])
    return 0.0, pitch, yaw


def skeleton_urdf(skeleton: Skeleton, name: str = 'human', prefix: str = '') -> str:
    """The URDF (XML text) of a skeleton; revolute joints named as ``DOF_NAMES``.

    Args:
        skeleton: the person; the joint origins are its segment offsets (metres).
        name: the robot name.
        prefix: prepended to every link name (for several people in one TF tree); joint names
            are not prefixed.

    Returns:
        The URDF document, UTF-8 text with an XML declaration and a trailing newline.
    """
    scale = float(sum(skeleton.bone_lengths[JOINT_NAMES.index(n)] for n in _LEG))
    sphere_radius = _num(_SPHERE_FRACTION * scale)
    cylinder_radius = _num(_CYLINDER_FRACTION * scale)
    robot = ET.Element('robot', {'name': name})
    material = ET.SubElement(robot, 'material', {'name': 'marker'})
    ET.SubElement(material, 'color', {'rgba': '0.9 0.6 0.2 1'})
    material = ET.SubElement(robot, 'material', {'name': 'segment'})
    ET.SubElement(material, 'color', {'rgba': '0.3 0.5 0.8 1'})

    links: dict[str, ET.Element] = {}

    def add_link(link_name: str) -> ET.Element:
        links[link_name] = ET.SubElement(robot, 'link', {'name': prefix + link_name})
        return links[link_name]

    def add_joint(joint_name: str, joint_type: str, parent: str, child: str,
                  xyz: np.ndarray, axis: str | None = None) -> None:
        joint = ET.SubElement(robot, 'joint', {'name': joint_name, 'type': joint_type})
        ET.SubElement(joint, 'parent', {'link': prefix + parent})
        ET.SubElement(joint, 'child', {'link': prefix + child})
        ET.SubElement(joint, 'origin', {'xyz': _vec(xyz), 'rpy': '0 0 0'})
        if axis is not None:
            ET.SubElement(joint, 'axis', {'xyz': _AXIS_XYZ[axis]})
            ET.SubElement(joint, 'limit', dict(_LIMIT))

    add_link(JOINT_NAMES[0])
    for j in range(1, NUM_JOINTS):
        joint_name, parent_link = JOINT_NAMES[j], JOINT_NAMES[PARENTS[j]]
        axes = JOINT_AXES[j]
        offset = skeleton.offsets[j]
        if not axes:
            add_link(joint_name)
            add_joint(f'{joint_name}_fixed', 'fixed', parent_link, joint_name, offset)
            continue
        previous = parent_link
        for k, axis in enumerate(axes):
            last = k == len(axes) - 1
            child = joint_name if last else f'{joint_name}_{axis}_link'
            add_link(child)
            add_joint(f'{joint_name}_{axis}', 'revolute', previous, child,
                      offset if k == 0 else np.zeros(3), axis)
            previous = child

    # Visuals, appended to the joints' own links (each link element exists by now).
    for j in range(NUM_JOINTS):
        visual = ET.SubElement(links[JOINT_NAMES[j]], 'visual')
        ET.SubElement(visual, 'origin', {'xyz': '0 0 0', 'rpy': '0 0 0'})
        geometry = ET.SubElement(visual, 'geometry')
        ET.SubElement(geometry, 'sphere', {'radius': sphere_radius})
        ET.SubElement(visual, 'material', {'name': 'marker'})
    for parent, child in SEGMENTS:
        offset = skeleton.offsets[child]
        visual = ET.SubElement(links[JOINT_NAMES[parent]], 'visual')
        ET.SubElement(visual, 'origin', {'xyz': _vec(offset / 2.0),
                                         'rpy': _vec(_segment_rpy(offset))})
        geometry = ET.SubElement(visual, 'geometry')
        ET.SubElement(geometry, 'cylinder', {'radius': cylinder_radius,
                                             'length': _num(float(np.linalg.norm(offset)))})
        ET.SubElement(visual, 'material', {'name': 'segment'})

    # Links first, then joints, each in tree order: easier to read than interleaved.
    children = list(robot)
    robot[:] = ([e for e in children if e.tag == 'material'] + [e for e in children
                if e.tag == 'link'] + [e for e in children if e.tag == 'joint'])
    ET.indent(robot, space='  ')
    comment = ('<!-- Generated by python -m stereo_mocap.core.body.urdf; do not edit. '
               'Revolute joints = stereo_mocap.core.body.joint_angles.DOF_NAMES. -->\n')
    return ('<?xml version="1.0"?>\n' + comment + ET.tostring(robot, encoding='unicode')
            + '\n')


def load_offsets(path) -> np.ndarray:
    """Rest offsets (16, 3), metres, from a YAML or JSON file.

    Args:
        path: a file holding either a list of 16 [x, y, z] in ``JOINT_NAMES`` order or a mapping
            from each joint name to its [x, y, z] offset in the parent's frame (the root's is
            ignored and may be left out).

    Returns:
        (16, 3) float64 offsets.
    """
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise StereoMocapError(f'cannot read skeleton offsets from {path}: {error}') from error
    if isinstance(data, dict):
        unknown = sorted(set(data) - set(JOINT_NAMES))
        missing = [n for n in JOINT_NAMES[1:] if n not in data]
        if unknown or missing:
            raise StereoMocapError(
                f'{path}: offsets mapping has unknown joints {unknown} and lacks {missing}')
        data = [data.get(n, [0.0, 0.0, 0.0]) for n in JOINT_NAMES]
    try:
        offsets = np.array(data, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise StereoMocapError(f'{path}: offsets must be numbers: {error}') from error
    if offsets.shape != (NUM_JOINTS, 3):
        raise StereoMocapError(
            f'{path}: expected {NUM_JOINTS} offsets [x, y, z], got shape {offsets.shape}')
    return offsets


def _skeleton_from_offsets(offsets: np.ndarray) -> Skeleton:
    """A Skeleton from rest offsets, its pelvis height taken from the lower ankle."""
    offsets = np.asarray(offsets, dtype=np.float64)
    rest = np.zeros_like(offsets)
    for parent, child in SEGMENTS:
        rest[child] = rest[parent] + offsets[child]
    lowest = min(rest[JOINT_NAMES.index('r_ankle'), 2], rest[JOINT_NAMES.index('l_ankle'), 2])
    return Skeleton(offsets=offsets, pelvis_height=float(-lowest))


def main(argv: list[str] | None = None) -> int:
    """Command line entry point: write the URDF to stdout or a file."""
    parser = argparse.ArgumentParser(
        prog='python -m stereo_mocap.core.body.urdf',
        description='Write the URDF of the 16-joint skeleton (revolute joints = DOF_NAMES).')
    source = parser.add_mutually_exclusive_group()
    source.add_argument('--height', type=float, default=DEFAULT_BODY_HEIGHT_M,
                        help='body height in metres for the default proportions '
                             f'(default {DEFAULT_BODY_HEIGHT_M})')
    source.add_argument('--offsets', type=Path,
                        help='YAML/JSON file of the 16 rest offsets instead of --height')
    parser.add_argument('--name', default='human', help='robot name (default human)')
    parser.add_argument('--prefix', default='', help='prefix for every link name')
    parser.add_argument('-o', '--output', type=Path, help='output file (default stdout)')
    args = parser.parse_args(argv)
    try:
        skeleton = (_skeleton_from_offsets(load_offsets(args.offsets)) if args.offsets
                    else Skeleton.from_height(args.height))
        text = skeleton_urdf(skeleton, name=args.name, prefix=args.prefix)
    except StereoMocapError as error:
        print(f'error: {error}', file=sys.stderr)
        return 2
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
