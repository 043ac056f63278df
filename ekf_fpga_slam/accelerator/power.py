"""The accelerator's energy per iteration and power per feature (paper, Table 6 and Fig. 5).

The power model is :class:`~ekf_fpga_slam.accelerator.config.PowerParams`: static power plus
an energy per useful FLOP plus an energy per external-memory byte, applied to the timing
model's report of one iteration (its time, FLOPs and bytes; :meth:`OpReport.energy_j`). At
an iteration rate u the accelerator is powered for the whole period, so one iteration
costs the static power over max(t, 1/u) (t: its emulated time; when it does not fit, the
iterations run back to back) plus its dynamic energy; its average power is that energy
over the same interval, and the power per feature divides it by n (Table 6's last row).

The paper's operating point is 1800 features at 14 Hz on 4 PEs at 70 MHz, with 1.3 W
(Section 5.1); :func:`calibrate_static` returns the static power that makes the model give
1.3 W there, which is the default of ``PowerParams.static_w``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

from ekf_fpga_slam.accelerator.config import AcceleratorConfig, PowerParams
from ekf_fpga_slam.accelerator.timing import OpReport, iteration_report
from ekf_fpga_slam.errors import ConfigError

#: the paper's operating point and figures (Section 5.1 and Table 6)
PAPER_FEATURES = 1800
PAPER_RATE_HZ = 14.0
PAPER_POWER_W = 1.3
#: Table 6, the FPGA and the two processors: device power [W], max features at 14 Hz
#: (Section 5.1 gives 572 and 131 for the processors; Table 6 rounds them to 0.57k, 0.13k),
#: power per feature [mW]
TABLE6: dict[str, tuple[float, int, float]] = {
    'FPGA': (1.3, 1800, 0.7),
    'Pentium M 1.6 GHz': (31.1, 572, 54.0),
    'ARM920T 200 MHz': (0.75, 131, 5.7),
}


@dataclass(frozen=True)
class Energy:
    """The energy figures of one iteration.

    :ivar features: n
    :ivar rate_hz: the iteration rate u
    :ivar time_s: the iteration's emulated time t
    :ivar period_s: the interval it is charged for, max(t, 1/u)
    :ivar static_j: static energy over that interval
    :ivar flop_j: energy of its FLOPs
    :ivar byte_j: energy of its external bytes
    """

    features: int
    rate_hz: float
    time_s: float
    period_s: float
    static_j: float
    flop_j: float
    byte_j: float

    @property
    def energy_j(self) -> float:
        """Energy per iteration [J]."""
        return self.static_j + self.flop_j + self.byte_j

    @property
    def power_w(self) -> float:
        """Average power over the interval [W]."""
        return self.energy_j / self.period_s

    @property
    def mw_per_feature(self) -> float:
        """Average power per feature [mW] (0 with an empty map)."""
        return 1e3 * self.power_w / self.features if self.features else 0.0

    def to_dict(self) -> dict[str, float]:
        """Return the figures as JSON-ready values.

        :return: energy_per_iteration_j, power_w, mw_per_feature and the three parts
        """
        return {'energy_per_iteration_j': self.energy_j, 'power_w': self.power_w,
                'mw_per_feature': self.mw_per_feature, 'static_energy_j': self.static_j,
                'flop_energy_j': self.flop_j, 'byte_energy_j': self.byte_j}


def energy(features: int, time_s: float, flops: int, external_bytes: int, rate_hz: float,
           power: PowerParams) -> Energy:
    """Apply the power model to one iteration's time, FLOPs and external bytes.

    :param features: n
    :param time_s: its emulated time [s]
    :param flops: its useful FLOPs
    :param external_bytes: bytes it read and wrote in the external banks
    :param rate_hz: the iteration rate
    :param power: the power model
    :return: the figures
    :raises ConfigError: if rate_hz is not > 0 or a count is negative
    """
    if not rate_hz > 0.0:
        raise ConfigError(f'rate_hz must be > 0, not {rate_hz!r}')
    if features < 0 or time_s < 0 or flops < 0 or external_bytes < 0:
        raise ConfigError(f'features, time, FLOPs and bytes must be >= 0, not '
                          f'{(features, time_s, flops, external_bytes)!r}')
    period = max(float(time_s), 1.0 / rate_hz)
    return Energy(features, rate_hz, float(time_s), period, power.static_w * period,
                  power.flop_j * flops, power.byte_j * external_bytes)


def report_energy(rep: OpReport, features: int, config: AcceleratorConfig) -> Energy:
    """Return the energy of an iteration report at the configured rate and power model.

    :param rep: the timing model's report of one iteration
    :param features: n
    :param config: rate and power model
    :return: the figures
    """
    return energy(features, rep.time_s, rep.total_flops, rep.read_bytes + rep.write_bytes,
                  config.rate_hz, config.power)


def iteration_energy(features: int, config: AcceleratorConfig) -> Energy:
    """Return the energy of one iteration at n features (timing model only).

    :param features: n
    :param config: the configuration
    :return: the figures
    """
    return report_energy(iteration_report(features, config), features, config)


def calibrate_static(config: AcceleratorConfig, features: int = PAPER_FEATURES,
                     rate_hz: float = PAPER_RATE_HZ, power_w: float = PAPER_POWER_W) -> float:
    """Return the static power that makes the model give ``power_w`` at the operating point.

    :param config: the platform (its FLOP and byte energies are kept)
    :param features: n at the operating point
    :param rate_hz: its iteration rate
    :param power_w: the power to reach [W]
    :return: static power [W]
    :raises ConfigError: if the dynamic power alone exceeds power_w
    """
    cfg = replace(config, rate_hz=rate_hz, power=replace(config.power, static_w=0.0))
    e = iteration_energy(features, cfg)
    static = power_w - (e.flop_j + e.byte_j) / e.period_s
    if static < 0.0:
        raise ConfigError(f'the dynamic power must be <= {power_w} W at the operating point, '
                          f'not {power_w - static:.3f} W')
    return static
