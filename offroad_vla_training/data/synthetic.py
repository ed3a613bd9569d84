"""A procedurally generated off-road world written in the ORAD-3D layout (DESIGN.md section 4).

Every drive follows a track over a heightfield: curvature segments (straight, gentle and sharp
bends both ways), grade segments (climbs, descents, crests, undulations), a little bank, rocks,
puddles, parked cars and people beside the way, and some rocks or puddles on it that the drive
swerves around. Each frame is rendered through the calibration's pinhole camera, so the bend
ahead, the slope and the obstacles are visible in the image; poses, ``local_path``, occupancy
and captions are written with the real formats and conventions. Optionally every drive is also
logged as a rosbag2 MCAP folder (``synthetic_bags``), so bag and ORAD-3D paths see the same
drives.

    python -m offroad_vla_training.synthetic --out /tmp/ORAD-3D --scenes 2 --frames 200 \\
        --seed 0 --width 640 --height 360 --bags /tmp/bags

Choices where the real format is not public: occupancy labels the terrain surface voxel of
every column (0 road on the track, 6 grass elsewhere, 4 water, 5 snow) and fills solid
obstacles (7 rock, 2 car, 3 person) from the ground up; ``gt_image/<ts>_fillcolor.png`` is a
single-channel mask, 255 on the visible track surface and 0 elsewhere; ``local_path`` carries
``timestamp`` as the integer ms stamp, ``curvature`` 0.0 and ``utm_pose`` zeros (meaningless
in the real data too). Besides the ORAD-3D files, each sequence gets ``synthetic_world.json``
(scene attributes and obstacles in the first frame's vehicle frame) for tests; ORAD-3D readers
ignore it.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import io
import json
import sys
import time
import zlib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from offroad_vla_training.common.file_output import write_atomic, write_text_atomic
from offroad_vla_training.data.synthetic_render import KIND_LABEL, render_view

from offroad_vla_training.data.synthetic_drive import (Drive, FRAME_MS, ODOM_PERIOD_NS, SPLITS,
                                                       SPLIT_SALT, camera_calibration, kept_frames,
                                                       local_path_record, make_drive, occupancy,
                                                       sequence_name)


_CAPTION_OPEN = [
    'The image shows {place} with {road} running through {veg}.',
    'The picture depicts {place}, where {road} crosses {veg}.',
    'This is {place} with {road} surrounded by {veg}.',
    'The scene captures {road} in {place}, bordered by {veg}.',
]
_PLACES = ['a rural countryside scene', 'an open field', 'a remote off-road area',
           'a quiet country landscape', 'a wide natural area']
_ROADS = {'dirt': ['a dirt track', 'an unpaved dirt road', 'a narrow earthen path'],
          'gravel': ['a gravel road', 'a loose gravel track', 'a stony unpaved road'],
          'concrete': ['a narrow concrete road', 'a worn concrete path', 'a paved lane'],
          'mud': ['a muddy track', 'a soft, muddy dirt road', 'a wet earthen path']}
_VEGS = {'grassland': ['green grass', 'grassy meadows', 'low green vegetation'],
         'crops': ['cultivated fields', 'crops and farmland', 'rows of crops'],
         'trees and bushes': ['trees and bushes', 'shrubs and scattered trees',
                              'dense bushes'],
         'dry grass': ['dry grass', 'yellowed grassland', 'withered vegetation']}
_WEATHER = {'clear': ['The weather looks clear and sunny.', 'The sky is clear with good '
                      'visibility.', 'It appears to be a bright, dry day.'],
            'overcast': ['The sky is overcast and gray.', 'The weather seems cloudy, '
                         'suggesting a cool day.', 'Heavy clouds cover the sky.'],
            'hazy': ['The air is hazy and the distance looks washed out.', 'A light haze '
                     'hangs over the landscape.'],
            'foggy': ['Fog reduces the visibility considerably.', 'The scene is foggy, '
                      'with distant objects fading away.'],
            'snowy': ['Patches of snow suggest cold weather.', 'It looks cold, with snow '
                      'lying on the ground in places.']}
_SURFACE_TAIL = [
    'The road is {cond} and appears passable, though caution is advised.',
    'The surface is {cond}; vehicles can pass if they drive carefully.',
    'Driving is possible, but the {cond} surface calls for a moderate speed.',
    'The path seems passable for off-road vehicles despite being {cond}.',
]
_CONDS = ['uneven in places', 'bumpy', 'relatively smooth', 'rough with some loose material',
          'slightly rutted', 'mostly flat with minor bumps']
# Said at random, independent of the drive: raw captions must carry no motion signal.
_RANDOM_MOTION = ['The road seems to curve to the left further ahead.',
                  'The road seems to curve to the right further ahead.',
                  'The road appears to run fairly straight.',
                  'The terrain looks gently rolling.', 'The ground looks mostly level.',
                  'There may be a slight climb in the distance.']
_OBSTACLE_HINTS = ['Some rocks or debris may be scattered along the way.',
                   'Puddles may form on the road after rain.',
                   'Watch out for stones on the surface.']


def caption(style: Mapping[str, str], rng: np.random.Generator) -> str:
    """A generic scene caption in the spirit of ORAD-3D's ``scene_data`` (weather, surface)."""
    first = str(rng.choice(_CAPTION_OPEN)).format(
        place=rng.choice(_PLACES), road=rng.choice(_ROADS[style['surface']]),
        veg=rng.choice(_VEGS[style['vegetation']]))
    parts = [first[0].upper() + first[1:], str(rng.choice(_WEATHER[style['weather']]))]
    if rng.random() < 0.35:
        parts.append(str(rng.choice(_RANDOM_MOTION)))
    if rng.random() < 0.3:
        parts.append(str(rng.choice(_OBSTACLE_HINTS)))
    parts.append(str(rng.choice(_SURFACE_TAIL)).format(cond=rng.choice(_CONDS)))
    return ' '.join(parts)


# ----------------------------------------------------------------------------------- writing

def _fmt(values: Iterable[float]) -> str:
    return ' '.join(f'{float(v):.9g}' for v in values)


def format_poses(stamps: Sequence[int], T_rel: np.ndarray) -> Tuple[str, np.ndarray]:
    """poses.txt text (``ts,x,y,z,roll,pitch,yaw``, degrees, Euler 'xyz') and the poses it
    encodes once parsed back (so derived files match what readers compute from the text)."""
    eul = Rotation.from_matrix(T_rel[:, :3, :3]).as_euler('xyz', degrees=True)
    lines, back = [], np.tile(np.eye(4), (len(stamps), 1, 1))
    for k, ts in enumerate(stamps):
        vals = [f'{v:.6f}' for v in (*T_rel[k, :3, 3], *eul[k])]
        lines.append(f'{ts},' + ','.join(vals))
        num = np.array([float(v) for v in vals])
        back[k, :3, :3] = Rotation.from_euler('xyz', num[3:], degrees=True).as_matrix()
        back[k, :3, 3] = num[:3]
    return '\n'.join(lines) + '\n', back


def default_supersample(width: int, height: int) -> int:
    """Anti-alias (2x) only small images, where edge lines would otherwise break up."""
    return 2 if width * height <= 160 * 120 else 1


def write_drive(drive: Drive, root: Path, bags_dir: Optional[Path] = None,
                bag_image: str = 'raw', supersample: Optional[int] = None) -> Path:
    """Write one drive in the ORAD-3D layout under ``root/<split>/<sequence>`` (and its bag)."""
    seq_dir = Path(root) / drive.split / drive.sequence
    dirs = {k: seq_dir / k for k in ('image_data', 'calib', 'local_path', 'scene_data',
                                     'occupancy', 'gt_image')}
    for d in dirs.values():
        d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([drive.rng_seed, 1])
    T0_inv = np.linalg.inv(drive.poses_world[0])
    T_rel_exact = T0_inv[None] @ drive.poses_world
    poses_text, T_rel = format_poses(drive.timestamps, T_rel_exact)
    write_text_atomic(seq_dir / 'poses.txt', poses_text)
    kept = kept_frames(T_rel)
    K, RT = drive.K, drive.RT
    calib_text = (f'cam_K: {_fmt(K.ravel())}\ncam_RT: {_fmt(RT.ravel())}\n'
                  f'lidar_R: {_fmt(np.eye(3).ravel())}\nlidar_T: {_fmt([0.0, 0.0, 1.9])}\n')
    R_vc = RT[:3, :3]
    cam_centre = -R_vc.T @ RT[:3, 3]
    ss = supersample if supersample is not None else default_supersample(drive.width,
                                                                         drive.height)
    _write_world_json(drive, seq_dir / 'synthetic_world.json', T0_inv)

    bag = None
    if bags_dir is not None:
        from offroad_vla_training.data.synthetic_bags import DriveBagWriter
        bag = DriveBagWriter(Path(bags_dir) / drive.split / drive.sequence, K, drive.width,
                             drive.height, image=bag_image)
    t0_ns = drive.timestamps[0] * 1_000_000
    t_end_ns = drive.timestamps[-1] * 1_000_000
    odom_ns = np.arange(t0_ns, t_end_ns + 1, ODOM_PERIOD_NS, dtype=np.int64)
    if bag is not None:
        odom = _odometry(drive, T0_inv, odom_ns, t0_ns)
    next_odom = 0
    try:
        for k, ts in enumerate(drive.timestamps[:drive.image_count]):
            T_w = drive.poses_world[k]
            R_cw = T_w[:3, :3] @ R_vc.T
            cam_pos = T_w[:3, :3] @ cam_centre + T_w[:3, 3]
            rgb, mask = render_view(drive.terrain, drive.palette, K, R_cw, cam_pos,
                                    drive.width, drive.height, supersample=ss)
            name = str(ts)
            ok, png = cv2.imencode('.png', cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_PNG_COMPRESSION, 1])
            write_atomic(dirs['image_data'] / f'{name}.png', png.tobytes())
            ok, mpng = cv2.imencode('.png', mask, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            write_atomic(dirs['gt_image'] / f'{name}_fillcolor.png', mpng.tobytes())
            write_text_atomic(dirs['calib'] / f'{name}.txt', calib_text)
            write_text_atomic(dirs['scene_data'] / f'{name}.txt', caption(drive.style, rng) + '\n')
            buf = io.BytesIO()
            np.save(buf, occupancy(drive, T_w))
            write_atomic(dirs['occupancy'] / f'{name}.npy', buf.getvalue())
            rec = local_path_record(T_rel, k, ts, kept, rng)
            if rec is not None:
                write_text_atomic(dirs['local_path'] / f'{name}.json', json.dumps(rec))
            if bag is not None:
                stamp = ts * 1_000_000
                while next_odom < len(odom_ns) and odom_ns[next_odom] <= stamp:
                    bag.write_pose(int(odom_ns[next_odom]), *(o[next_odom] for o in odom))
                    next_odom += 1
                bag.write_image(stamp, rgb)
        if bag is not None:
            while next_odom < len(odom_ns):
                bag.write_pose(int(odom_ns[next_odom]), *(o[next_odom] for o in odom))
                next_odom += 1
            bag.close()
            bag = None
    finally:
        if bag is not None:
            bag.abort()
    return seq_dir


def _odometry(drive: Drive, T0_inv: np.ndarray, stamps_ns: np.ndarray, t0_ns: int):
    """Poses (first frame = origin) and body-frame twists (model axes) at the given stamps."""
    t = (stamps_ns - t0_ns) / 1e9
    h = 0.005
    T = T0_inv[None] @ drive.pose_at_time(np.concatenate([t - h, t, t + h]))
    n = len(t)
    Tm, Tc, Tp = T[:n], T[n:2 * n], T[2 * n:]
    R = Tc[:, :3, :3]
    Rt = np.transpose(R, (0, 2, 1))
    lin = np.einsum('nab,nb->na', Rt, (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h))
    dR = Rt @ (Tp[:, :3, :3] - Tm[:, :3, :3]) / (2 * h)
    ang = np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0],
                    dR[:, 1, 0] - dR[:, 0, 1]], axis=1) / 2.0
    return Tc, lin, ang


def _write_world_json(drive: Drive, path: Path, T0_inv: np.ndarray) -> None:
    obs = []
    ter = drive.terrain
    for ob in ter.obstacles:
        g = float(ter.ground(np.array([ob.x]), np.array([ob.y]))[0])
        p = T0_inv @ np.array([ob.x, ob.y, g, 1.0])
        obs.append({'kind': ob.kind, 'label': KIND_LABEL[ob.kind],
                    'centre': [round(float(v), 4) for v in p[:3]],
                    'half_extents': [round(ob.a, 4), round(ob.b, 4)],
                    'height': round(ob.height, 4), 'on_track': bool(ob.on_track)})
    info = {'generator': 'offroad_vla_training.synthetic', 'split': drive.split,
            'sequence': drive.sequence, 'seed': int(drive.rng_seed), 'style': drive.style,
            'track_half_width': round(ter.half_width, 4),
            'frame': 'first frame vehicle frame (x right, y forward, z up)',
            'obstacles': obs}
    write_text_atomic(path, json.dumps(info, indent=1))


# ------------------------------------------------------------------------------ entry points

def _scene_counts(scenes: Union[int, Mapping[str, int], Sequence[int]],
                  splits: Sequence[str]) -> Dict[str, int]:
    if isinstance(scenes, Mapping):
        counts = {sp: int(scenes.get(sp, 0)) for sp in splits}
    elif isinstance(scenes, (list, tuple)):
        if len(scenes) != len(splits):
            raise ValueError(f'scenes has {len(scenes)} counts for {len(splits)} splits')
        counts = {sp: int(n) for sp, n in zip(splits, scenes)}
    else:
        counts = {sp: int(scenes) for sp in splits}
    for sp, n in counts.items():
        if n < 0:
            raise ValueError(f'scenes for split {sp!r} must be >= 0, got {n}')
    return counts


# Clear turns and slopes as the evaluation counts them: the final waypoint (4 s ahead) more
# than 1.5 m to one side, or more than 0.4 m up or down.
BALANCE_HORIZON_S = 4.0
CLEAR_TURN_M = 1.5
CLEAR_SLOPE_M = 0.4


def turn_and_slope_counts(drive: Drive) -> Tuple[int, int]:
    """(right minus left clear turns, climbs minus descents) over the drive's image frames."""
    end = drive.future_ends(BALANCE_HORIZON_S)
    x, z = end[:, 0], end[:, 2]
    return (int(np.sum(x > CLEAR_TURN_M) - np.sum(x < -CLEAR_TURN_M)),
            int(np.sum(z > CLEAR_SLOPE_M) - np.sum(z < -CLEAR_SLOPE_M)))


@dataclass(frozen=True)
class DrivePlan:
    """Everything ``make_drive`` needs for one drive of a world."""

    split: str
    sequence: str
    start: _dt.datetime
    frames: int
    seed: int
    width: int
    height: int
    pose_tail_s: float = 0.0
    frame_ms: int = FRAME_MS
    mirror: bool = False
    flip_grade: bool = False


def plan_world(scenes, frames, seed: int = 0, splits: Sequence[str] = SPLITS,
               width: int = 256, height: int = 144, pose_tail_s: float = 0.0,
               balance: bool = True, frame_ms: int = FRAME_MS) -> List[DrivePlan]:
    """The drives of a world, in order. With ``balance`` each drive is mirrored and/or its
    grades flipped when that brings its split's count of clear right vs left turns (and of
    climbs vs descents) closer to even (greedy, drive by drive, from the cheap motion-only
    plan of each drive)."""
    counts = _scene_counts(scenes, splits)
    per_split = _frame_counts(frames, splits)
    taken: set = set()
    names_rng = np.random.default_rng([int(seed), 7919])
    plans = []
    for split in splits:
        salt = SPLIT_SALT.get(split, zlib.crc32(split.encode()) & 0xFFFF)
        lr = ud = 0
        for scene in range(counts[split]):
            sequence, day = sequence_name(names_rng, taken)
            drive_seed = int(np.random.default_rng([int(seed), salt, scene]).integers(2 ** 62))
            plan = DrivePlan(split, sequence, day, per_split[split], drive_seed, int(width),
                             int(height), float(pose_tail_s), int(frame_ms))
            if balance:
                d_lr, d_ud = turn_and_slope_counts(make_planned(plan, plan_only=True))
                mirror, flip = lr * d_lr > 0, ud * d_ud > 0
                if mirror or flip:
                    plan = dataclasses.replace(plan, mirror=mirror, flip_grade=flip)
                    # Mirrored swerves and thresholds make it not quite the negation.
                    d_lr, d_ud = turn_and_slope_counts(make_planned(plan, plan_only=True))
                lr += d_lr
                ud += d_ud
            plans.append(plan)
    return plans


def make_planned(plan: DrivePlan, plan_only: bool = False) -> Drive:
    return make_drive(plan.split, plan.sequence, plan.start, plan.frames, plan.seed, plan.width,
                      plan.height, pose_tail_s=plan.pose_tail_s, mirror=plan.mirror,
                      flip_grade=plan.flip_grade, plan_only=plan_only, frame_ms=plan.frame_ms)


def _frame_counts(frames, splits: Sequence[str]) -> Dict[str, int]:
    if isinstance(frames, Mapping):
        missing = [sp for sp in splits if sp not in frames]
        if missing:
            raise ValueError(f'frames has no count for split(s) {missing}')
        out = {sp: int(frames[sp]) for sp in splits}
    else:
        out = {sp: int(frames) for sp in splits}
    for sp, n in out.items():
        if n < 2:
            raise ValueError(f'frames must be >= 2, got {n} for split {sp!r}')
    return out


def _write_planned(plan: DrivePlan, root: Path, bags: Optional[Path], bag_image: str,
                   supersample: Optional[int]) -> str:
    """Make and write one planned drive; its progress line."""
    start = time.perf_counter()
    write_drive(make_planned(plan), root, bags, bag_image, supersample=supersample)
    seconds = time.perf_counter() - start
    return f'{plan.split}/{plan.sequence}: {plan.frames} frames in {seconds:.1f} s'


def generate_world(out, scenes: Union[int, Mapping[str, int], Sequence[int]] = 2,
                   frames: Union[int, Mapping[str, int]] = 70, seed: int = 0, width: int = 256,
                   height: int = 144, bags_dir=None, splits: Sequence[str] = SPLITS,
                   bag_image: str = 'raw', progress: bool = False,
                   supersample: Optional[int] = None, pose_tail_s: float = 0.0,
                   balance: bool = True, bag_splits: Optional[Sequence[str]] = None,
                   workers: int = 1, frame_ms: int = FRAME_MS) -> Path:
    """Generate a synthetic ORAD-3D root at ``out`` (``out/<split>/<sequence>/...``).

    Args:
        out: the dataset root to write (created; existing drives of the same name are
            overwritten).
        scenes: drives per split (an int for all, or a mapping / sequence per split).
        frames: image frames per drive, an int or a mapping per split.
        seed: everything is a deterministic function of it (and of the other arguments).
        width, height: image size; the calibration scales with it.
        bags_dir: when given, each drive is also written as a rosbag2 MCAP folder at
            ``bags_dir/<split>/<sequence>``.
        splits: split folder names.
        bag_image: ``raw`` (sensor_msgs/Image rgb8) or ``compressed`` (CompressedImage jpeg).
        progress: print one line per drive.
        supersample: render at this factor and downsample (default: 2 for images up to
            160x120, else 1).
        pose_tail_s: seconds of poses (and odometry) after each drive's last image, so that
            every image frame has its future trajectory (0: one pose per image, as ORAD-3D).
        balance: mirror drives / flip their grades so that each split holds about as many
            clear left as right turns and climbs as descents (see ``plan_world``).
        bag_splits: the splits written as bags (default: all, when ``bags_dir`` is given).
        workers: processes writing drives (Linux; the world is the same for any number).
        frame_ms: time between frames (and poses), ms: 100 is ORAD-3D's 10 Hz.

    Returns:
        The root path.

    Raises:
        ValueError: on a bad count, size or bag image mode.
    """
    if bag_image not in ('raw', 'compressed'):
        raise ValueError(f"bag_image must be 'raw' or 'compressed', got {bag_image!r}")
    camera_calibration(int(width), int(height))   # validates the size
    plans = plan_world(scenes, frames, seed, splits, int(width), int(height),
                       float(pose_tail_s), balance, int(frame_ms))
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    for split in splits:
        (root / split).mkdir(exist_ok=True)
    bag_for = set(splits if bag_splits is None else bag_splits)

    jobs = [(plan, root, Path(bags_dir) if bags_dir is not None and plan.split in bag_for
             else None, bag_image, supersample) for plan in plans]
    if int(workers) > 1 and len(jobs) > 1:
        # Each drive is a pure function of its plan, written to its own files: any number of
        # processes writes the same world.
        with ProcessPoolExecutor(max_workers=min(int(workers), len(jobs))) as pool:
            lines = list(pool.map(_write_planned, *zip(*jobs)))
    else:
        lines = [_write_planned(*job) for job in jobs]
    if progress:
        for line in lines:
            print(line, file=sys.stderr, flush=True)
    return root


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog='offroad_vla_synthetic',
        description='Write a synthetic off-road world in the ORAD-3D layout '
                    '(and optionally as rosbag2 MCAP bags).')
    parser.add_argument('--out', required=True, type=Path, help='dataset root to write')
    parser.add_argument('--scenes', type=int, default=2, help='drives per split')
    parser.add_argument('--frames', type=int, default=200, help='frames per drive (10 Hz)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--width', type=int, default=640)
    parser.add_argument('--height', type=int, default=360)
    parser.add_argument('--splits', nargs='+', default=list(SPLITS))
    parser.add_argument('--bags', type=Path, default=None,
                        help='also write each drive as a rosbag2 MCAP folder under this dir')
    parser.add_argument('--bag-image', choices=('raw', 'compressed'), default='raw')
    parser.add_argument('--pose-tail', type=float, default=0.0, metavar='SECONDS',
                        help='poses logged this long after the last image of each drive, so '
                             'every image has its future (default: 0, one pose per image)')
    parser.add_argument('--no-balance', action='store_true',
                        help='do not mirror drives to balance left/right turns and slopes')
    parser.add_argument('--workers', type=int, default=1, help='processes writing drives')
    parser.add_argument('--frame-ms', type=int, default=FRAME_MS,
                        help='time between frames in ms (default: %(default)s, 10 Hz)')
    parser.add_argument('--quiet', action='store_true')
    args = parser.parse_args(argv)
    try:
        generate_world(args.out, scenes=args.scenes, frames=args.frames, seed=args.seed,
                       width=args.width, height=args.height, bags_dir=args.bags,
                       splits=args.splits, bag_image=args.bag_image, progress=not args.quiet,
                       pose_tail_s=args.pose_tail, balance=not args.no_balance,
                       workers=args.workers, frame_ms=args.frame_ms)
    except ValueError as exc:
        parser.error(str(exc))
    return 0
