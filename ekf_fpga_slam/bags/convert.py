"""``ekf-fpga-slam convert FORMAT …``: dispatch to the data set's converter."""
from __future__ import annotations

import argparse

from ekf_fpga_slam.errors import ConfigError


def cli_convert(args: argparse.Namespace) -> int:
    """Run ``ekf-fpga-slam convert mrclam …`` or ``convert carpark …``.

    :param args: parsed arguments (``format`` names the converter)
    :return: exit status
    :raises ConfigError: for an unknown format
    """
    if args.format == 'mrclam':
        from ekf_fpga_slam.bags.mrclam import cli_convert as mrclam
        return mrclam(args)
    if args.format == 'carpark':
        from ekf_fpga_slam.bags.carpark import cli_convert_carpark
        return cli_convert_carpark(args)
    raise ConfigError(f"format must be 'mrclam' or 'carpark', not {args.format!r}")
