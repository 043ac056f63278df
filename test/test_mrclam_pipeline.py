"""MRCLAM Dataset 6 through the whole pipeline (skips without ../shared/datasets)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from ekf_fpga_slam.bags.storage import params_path, read_params
from ekf_fpga_slam.bags.streams import read_input_bag
from ekf_fpga_slam.cli import main as cli
from ekf_fpga_slam.evaluation.evaluate import evaluate, evaluate_bags
from ekf_fpga_slam.evaluation.offline import run_reference

pytestmark = [pytest.mark.ros, pytest.mark.dataset]


def test_replayed_pipeline_is_within_10_percent_of_the_float64_reference(
        mrclam6: Path, tmp_path: Path, ros_domain: int):
    bag = tmp_path / 'robot1'
    assert cli(['convert', 'mrclam', str(mrclam6), '--robot', '1', '--out', str(bag),
                '--duration', '60']) == 0
    out = tmp_path / 'run'
    proc = subprocess.run([sys.executable, '-m', 'ekf_fpga_slam.cli', 'replay', str(bag),
                           '--record', str(out), '--quiet', '--timeout', '120'],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    replayed = evaluate_bags(out, bag).report['pose']['ate_rmse_m']
    data = read_input_bag(bag)
    assert data.truth is not None
    ref_run = run_reference(data, read_params(params_path(bag)))
    reference = evaluate(ref_run.estimates, data.truth, data.truth_map,
                         by_id=True).report['pose']['ate_rmse_m']
    assert replayed <= 1.10 * reference, (replayed, reference)
    assert replayed < 0.5
