"""The ``ekf-fpga-slam`` command-line tool.

Each subcommand's parser is declared here; its work lives in the module named by
``_TARGETS`` and is imported only when that subcommand runs (so ``accel-report`` never
loads rclpy). Errors go to stderr with exit status 2 for usage and 1 for failures.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

from ekf_fpga_slam.errors import EkfSlamError
from ekf_fpga_slam.parameters import P

#: subcommand → "module:function"; the function takes the parsed namespace, returns a status.
_TARGETS: dict[str, str] = {
    'replay': 'ekf_fpga_slam.nodes.replay:cli_replay',
    'sim': 'ekf_fpga_slam.bags.sim:cli_sim',
    'convert': 'ekf_fpga_slam.bags.convert:cli_convert',
    'evaluate': 'ekf_fpga_slam.evaluation.report:cli_evaluate',
    'reference': 'ekf_fpga_slam.evaluation.offline:cli_reference',
    'accel-report': 'ekf_fpga_slam.accelerator.report:cli_accel_report',
    'paper': 'ekf_fpga_slam.paper:cli_paper',
    'bench': 'ekf_fpga_slam.bench.cli:cli_bench',
    'demo': 'ekf_fpga_slam.demo:cli_demo',
}


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be an integer >= 1, not {text!r}')
    return value


def _nonneg_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f'must be an integer >= 0, not {text!r}')
    return value


#: the largest ROS_DOMAIN_ID whose DDS ports fit in 16 bits (ROS 2's "About Domain ID")
MAX_DOMAIN_ID = 232
#: the largest ROS_DOMAIN_ID whose ports stay below Linux's ephemeral range (32768 on): a
#: higher one's ports may already be held by other processes' sockets (ROS 2's advice)
SAFE_DOMAIN_ID = 101


def _domain_id(text: str) -> int:
    value = int(text)
    if not 0 <= value <= MAX_DOMAIN_ID:
        raise argparse.ArgumentTypeError(
            f'must be an integer in 0..{MAX_DOMAIN_ID} (a DDS domain), not {text!r}')
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f'must be a number > 0, not {text!r}')
    return value


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser with every subcommand.

    :return: the parser
    """
    p = argparse.ArgumentParser(prog='ekf-fpga-slam',
                                description='EKF-SLAM with an emulated FPGA accelerator.')
    sub = p.add_subparsers(dest='command', required=True, metavar='COMMAND')

    s = sub.add_parser('replay', help='replay a bag through both nodes and record the outputs')
    s.add_argument('bag', help='rosbag2 directory or .mcap file')
    s.add_argument('--record', required=True, metavar='OUT', help='output rosbag2 directory')
    s.add_argument('--params', metavar='FILE', help='ROS 2 params YAML handed to both nodes')
    s.add_argument('--rate', type=_positive_float, default=None, metavar='R',
                   help='playback rate (1 = real time); default: lossless, as fast as possible')
    s.add_argument('--backend', choices=P.backend.choices, default=None,
                   help='accelerator backend (overrides the params file)')
    s.add_argument('--domain-id', type=_domain_id, default=None,
                   help=f'ROS_DOMAIN_ID for the nodes, 0..{SAFE_DOMAIN_ID} on Linux (default: '
                        f'the environment)')
    s.add_argument('--timeout', type=_positive_float, default=600.0,
                   help='give up after this many seconds without progress')
    s.add_argument('--quiet', action='store_true', help='no progress bar')
    s.add_argument('--odom-tf', action='store_true',
                   help="also publish each odometry pose on /tf as odom -> base, as a robot's "
                        "driver does (for odom_source: tf)")

    s = sub.add_parser('sim', help='write a synthetic bag with inputs and ground truth')
    s.add_argument('--out', required=True, metavar='BAG', help='output rosbag2 directory')
    s.add_argument('--landmarks', type=_positive_int, default=50, metavar='N')
    s.add_argument('--duration', type=_positive_float, default=60.0, metavar='S')
    s.add_argument('--seed', type=int, default=0, metavar='K')
    s.add_argument('--unknown-ids', action='store_true', help='detections carry id = -1')
    s.add_argument('--rate-hz', type=_positive_float, default=None, metavar='HZ',
                   help='detection frame rate (default 14)')
    s.add_argument('--odom-hz', type=_positive_float, default=None, metavar='HZ',
                   help='odometry rate (default 50)')
    s.add_argument('--max-range', type=_positive_float, default=None, metavar='M',
                   help='sensor range (default 8 m)')
    s.add_argument('--fov', type=_positive_float, default=None, metavar='RAD',
                   help='full field of view (default pi)')
    s.add_argument('--in-view', type=_positive_float, default=None, metavar='K',
                   help='target mean number of landmarks in view (sets the density, default 10)')
    s.add_argument('--speed', type=_positive_float, default=None, metavar='V',
                   help='nominal speed (default 1 m/s)')
    s.add_argument('--clutter', type=float, default=None, metavar='RATE',
                   help='mean false detections per frame (default 0)')
    s.add_argument('--miss-rate', type=float, default=None, metavar='P',
                   help='probability of missing a visible landmark (default 0)')
    s.add_argument('--range-std', type=_positive_float, default=None, metavar='M')
    s.add_argument('--bearing-std', type=_positive_float, default=None, metavar='RAD')
    s.add_argument('--v-std', type=float, default=None, metavar='V')
    s.add_argument('--omega-std', type=float, default=None, metavar='W')
    scan = s.add_argument_group('laser scans (--scan)')
    scan.add_argument('--scan', action='store_true',
                      help='write sensor_msgs/LaserScan on scan (poles, walls, clutter) '
                           'instead of point detections on landmarks')
    scan.add_argument('--beams', type=_positive_int, default=None, metavar='N',
                      help='beams per scan over --fov (default 1080 over 3*pi/2)')
    scan.add_argument('--walls', type=_nonneg_int, default=None, metavar='N',
                      help='walls along the loop (default 20)')
    scan.add_argument('--wall-length', type=_positive_float, default=None, metavar='M')
    scan.add_argument('--min-diameter', type=_positive_float, default=None, metavar='M',
                      help='smallest pole diameter (default 0.1 m)')
    scan.add_argument('--max-diameter', type=_positive_float, default=None, metavar='M',
                      help='largest pole diameter (default 0.4 m)')
    scan.add_argument('--scan-range-std', type=float, default=None, metavar='M',
                      help='range noise of each beam (default 0.02 m)')
    scan.add_argument('--scan-clutter', type=float, default=None, metavar='RATE',
                      help='mean spurious returns per scan (default 5)')
    scan.add_argument('--scan-miss-rate', type=float, default=None, metavar='P',
                      help='probability that a beam returns nothing (default 0.01)')

    s = sub.add_parser('convert', help='convert a dataset into a bag')
    conv = s.add_subparsers(dest='format', required=True, metavar='FORMAT')
    m = conv.add_parser('mrclam', help='a UTIAS MRCLAM robot run')
    m.add_argument('dataset_dir', metavar='DATASET_DIR')
    m.add_argument('--robot', type=_positive_int, required=True, metavar='N')
    m.add_argument('--out', required=True, metavar='BAG')
    m.add_argument('--strip-ids', action='store_true', help='write id = -1 for every detection')
    m.add_argument('--duration', type=_positive_float, default=None, metavar='S',
                   help='only the first S seconds after the first odometry row')
    m = conv.add_parser('carpark', help='the ACFR car park run (laser scans, odometry, GPS)')
    m.add_argument('dataset_dir', metavar='DATASET_DIR')
    m.add_argument('--out', required=True, metavar='BAG')

    s = sub.add_parser('evaluate', help='accuracy of a recorded run against ground truth')
    s.add_argument('out', metavar='OUT', help='recorded rosbag2 directory (replay --record)')
    s.add_argument('--truth', required=True, metavar='BAG', help='bag with ground_truth/*')
    s.add_argument('--json', action='store_true', help='print JSON instead of a table')
    s.add_argument('--report', metavar='DIR', help='also write report.json and PNG figures')
    s.add_argument('--match', choices=('auto', 'id', 'position'), default='auto',
                   help='landmark matching (auto: by id when the inputs carry ids)')
    s.add_argument('--gate', type=_positive_float, default=1.0, metavar='M',
                   help='position matching gate (default 1 m)')

    s = sub.add_parser('reference', help='run the soft-core over the float64 reference EKF on '
                                         'a bag (no ROS)')
    s.add_argument('bag', metavar='BAG', help='input bag (rosbag2 directory or .mcap)')
    s.add_argument('--out', required=True, metavar='OUT', help='output rosbag2 directory')
    s.add_argument('--params', metavar='FILE', help='params YAML (default: BAG/params.yaml)')
    s.add_argument('--map-every', type=_nonneg_int, default=0, metavar='K',
                   help='write slam/landmarks every K frames (default: only the last)')
    s.add_argument('--nis-gate', type=_positive_float, default=None, metavar='X',
                   help='gate known-id detections with innovation NIS above X (e.g. 13.8; '
                        'default: the params file\'s known_gate_confidence)')

    s = sub.add_parser('accel-report', help="the emulated accelerator's figures at N features")
    s.add_argument('--features', type=_nonneg_int, required=True, metavar='N')
    s.add_argument('--pes', type=_positive_int, default=P.pes.default, metavar='P')
    s.add_argument('--buffer', type=_positive_int, default=P.buffer.default, metavar='J')
    s.add_argument('--clock-mhz', type=_positive_float, default=P.clock_mhz.default,
                   metavar='F')
    s.add_argument('--state-size', type=_positive_int, default=2, metavar='S')
    s.add_argument('--rate-hz', type=_positive_float, default=P.rate_hz.default, metavar='U')
    s.add_argument('--banks', type=_positive_int, default=P.banks.default)
    s.add_argument('--schedule', choices=P.schedule.choices, default=P.schedule.default,
                   help=P.schedule.description)
    s.add_argument('--local-landmarks', type=_nonneg_int, default=P.local_map_landmarks.default,
                   metavar='L', help='local map size of the join figures (default: '
                   'local_map_landmarks)')
    s.add_argument('--fused', type=_nonneg_int, default=0, metavar='K',
                   help='landmarks of the local map the global map holds too (fused at the '
                        'join; default 0)')
    s.add_argument('--json', action='store_true')

    s = sub.add_parser('paper', help="reproduce the paper's tables and figures from the emulator")
    s.add_argument('--out', default='out/paper', metavar='DIR')
    s.add_argument('--host-package-w', type=_positive_float, default=None, metavar='W',
                   help="assumed power of this machine's CPUs for the host backend's row of "
                        'Table 6 (default: see ekf_fpga_slam.paper.HOST_CORE_W)')
    s.add_argument('--no-host', action='store_true',
                   help="skip measuring the host backend (Table 6's host row)")

    s = sub.add_parser('bench', help='the performance benchmark')
    s.add_argument('--out', default='out/bench', metavar='DIR')
    s.add_argument('--quick', action='store_true', help='a reduced run for tests')
    s.add_argument('--json', action='store_true', help='print JSON instead of a table')

    s = sub.add_parser('demo', help='the main job: replay the bundled bag and write a report')
    s.add_argument('--out', default='out/demo', metavar='DIR')
    return p


def _resolve(target: str) -> Callable[[argparse.Namespace], int]:
    module, func = target.split(':')
    fn: Callable[[argparse.Namespace], int] = getattr(importlib.import_module(module), func)
    return fn


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line tool.

    :param argv: arguments (default: ``sys.argv[1:]``)
    :return: exit status
    """
    args = build_parser().parse_args(argv)
    try:
        return int(_resolve(_TARGETS[args.command])(args))
    except EkfSlamError as exc:
        print(f'ekf-fpga-slam {args.command}: error: {exc}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == '__main__':
    sys.exit(main())
