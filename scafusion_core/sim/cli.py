"""``scafusion sim``: record procedural lunar scenes as rosbag2 bags.

With ``--scenes K`` (K > 1) the output ``BAG`` becomes a folder holding ``BAG/scene_000``,
``BAG/scene_001``, ... recorded with seeds ``N, N+1, ...``. ``--camera-hz`` lowers the camera
rate (default 10 Hz, the paper's rig) to cut rendering time for training sets. Each bag holds
``ground_truth.json`` (2 Hz keyframes on every 5th LiDAR scan).
"""
import argparse
import os
import sys


def build_parser():
    """Return the argument parser."""
    p = argparse.ArgumentParser(prog='scafusion sim', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--out', required=True, help='output bag directory (must not exist)')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--duration', type=float, default=10.0, help='seconds of driving')
    p.add_argument('--width', type=int, default=1900)
    p.add_argument('--height', type=int, default=1200)
    p.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap')
    p.add_argument('--compressed', action='store_true',
                   help='publish /rgb_data as sensor_msgs/CompressedImage (jpeg)')
    p.add_argument('--camera-hz', type=float, default=10.0,
                   help='camera rate (Hz); lower it for training sets, e.g. 2')
    p.add_argument('--scenes', type=int, default=1, help='record K scenes with seeds N..N+K-1')
    p.add_argument('--boulder-fields', type=int, default=0, metavar='N',
                   help='N dense boulder fields (fresh-crater ejecta) beside the path per scene '
                        '(docs/simulator.md); 0 = the uniform rock field only')
    p.add_argument('--path-clear', type=float, default=3.0, metavar='M',
                   help='half-width (m) of the rock-free corridor along the rover path '
                        '(default 3; smaller values bring rocks within the stopping distance, '
                        'as the planner benchmark needs: docs/simulator.md)')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    return p


def main(argv=None) -> int:
    """Run the verb."""
    args = build_parser().parse_args(argv)
    if os.path.exists(args.out):
        print(f'scafusion sim: output exists, refusing to overwrite: {args.out}', file=sys.stderr)
        return 1
    if (args.duration <= 0 or args.scenes < 1 or args.camera_hz < 0 or args.boulder_fields < 0
            or args.path_clear < 0):
        print('scafusion sim: --duration, --scenes, --camera-hz, --boulder-fields and '
              '--path-clear must be positive', file=sys.stderr)
        return 2
    from scafusion_core.sim.objects import ObjectConfig
    from scafusion_core.sim.record import record
    from scafusion_core.sim.scene import SceneConfig
    objects = ObjectConfig(boulder_fields=args.boulder_fields, path_clear=args.path_clear)
    scene_cfg = SceneConfig(objects=objects)
    outs = [args.out]
    if args.scenes > 1:
        os.makedirs(args.out)
        outs = [os.path.join(args.out, f'scene_{k:03d}') for k in range(args.scenes)]
    for k, out in enumerate(outs):
        gt = record(out, args.seed + k, args.duration, args.width, args.height, args.storage,
                    args.compressed, args.camera_hz, progress=not args.quiet,
                    scene_cfg=scene_cfg, label=f'scene {k + 1}/{len(outs)} seed {args.seed + k}')
        print(summary_line(out, args, args.seed + k, gt))
    return 0


def summary_line(out: str, args, seed: int, gt: dict) -> str:
    """One line per recorded bag: what it holds and the split ``scafusion bag2nus`` gives it."""
    from scafusion_core.data.bag2nus import default_split
    size = sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(out)
               for f in files)
    frames = gt.get('keyframes', [])
    boxes = sum(len(kf.get('boxes', [])) for kf in frames)
    split = default_split(os.path.basename(os.path.normpath(out)), seed)
    return (f'sim: wrote {out}: seed {seed}, {args.duration:g} s, {len(frames)} key frames, '
            f'{boxes} GT boxes, camera {args.width}x{args.height} at {args.camera_hz:g} Hz, '
            f'{size / 1e6:.1f} MB; bag2nus without --split puts it in {split} (by seed, '
            'else a hash of the bag name: README "Quick start")')


if __name__ == '__main__':
    sys.exit(main())
