"""The ``evaluate`` command and its report directory: report.json, summary.txt, figures."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from ekf_fpga_slam.evaluation.evaluate import Evaluation, evaluate_bags, format_table
from ekf_fpga_slam.evaluation.figures import write_figures


def write_report(out_dir: str | Path, ev: Evaluation) -> str:
    """Write the figures, ``report.json`` and ``summary.txt`` of an evaluation.

    The figures' paths go into ``ev.report['figures']`` before the report is written.

    :param out_dir: the report directory (created)
    :param ev: the evaluation
    :return: the summary table (what ``summary.txt`` holds, without its final newline)
    """
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    ev.report['figures'] = [str(p) for p in write_figures(d, ev)]
    table = format_table(ev.report)
    (d / 'report.json').write_text(json.dumps(ev.report, indent=2))
    (d / 'summary.txt').write_text(table + '\n')
    return table


def cli_evaluate(args: argparse.Namespace) -> int:
    """Run ``ekf-fpga-slam evaluate OUT --truth BAG [--json] [--report DIR]``.

    :param args: parsed arguments (out, truth, json, report; optional match, gate)
    :return: exit status 0
    :raises BagError: if a bag is missing or lacks the topics
    """
    ev = evaluate_bags(args.out, args.truth, match=getattr(args, 'match', None) or 'auto',
                       gate=getattr(args, 'gate', None) or 1.0)
    if getattr(args, 'report', None):
        write_report(args.report, ev)
    if args.json:
        print(json.dumps(ev.report, indent=2))
    else:
        print(format_table(ev.report))
    return 0
