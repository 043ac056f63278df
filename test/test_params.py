"""The parameter table: one row per parameter, and everything derived from it.

Each check here fails on a deliberate break: add a row without a reader (or read
``cfg[P.x]`` in a node whose column does not name it) and the declared-equals-read test
fails; edit a row's description without ``make docs`` and the docs test fails; write a
literal default into a core's configuration field and the no-restated-default test fails.
"""
from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest

from ekf_fpga_slam import parameters as pt
from ekf_fpga_slam.cli import build_parser
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.parameters import ACCELERATOR, EXTRACTOR, SOFTCORE, P, Values

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / 'ekf_fpga_slam'
#: node → the module that is the node
NODE_MODULES = {SOFTCORE: PKG / 'nodes' / 'softcore_node.py',
                ACCELERATOR: PKG / 'nodes' / 'accelerator_node.py',
                EXTRACTOR: PKG / 'nodes' / 'landmark_extractor_node.py'}
#: modules whose functions a node calls to read parameters for it
HELPERS = (PKG / 'parameters.py', PKG / 'nodes' / 'common.py')
#: the core configurations whose fields take their defaults from the table
CORE_CONFIGS = {PKG / 'softcore' / 'config.py': 'SoftCoreConfig',
                PKG / 'accelerator' / 'config.py': 'AcceleratorConfig',
                PKG / 'accelerator' / 'health.py': 'HealthConfig',
                PKG / 'frontend' / 'extractor.py': 'ExtractorConfig'}
#: core fields named as a row that do not take its default, and why
NOT_FROM_THE_TABLE = {
    # no default: whoever builds the soft-core states the noise (the nodes take the rows')
    ('SoftCoreConfig', 'range_std'), ('SoftCoreConfig', 'bearing_std'),
    ('SoftCoreConfig', 'v_std'), ('SoftCoreConfig', 'omega_std'),
    # the row's 0 (unbounded) is inf here (parameters.softcore_config converts)
    ('SoftCoreConfig', 'max_range'),
}
#: a core field whose name is not the row's
#: declared but read by no code (none now; a row belongs here only with its reason)
UNREAD: dict[str, set[str]] = {}
FIELD_ROWS = {('HealthConfig', 'every_ops'): 'health_every_ops',
              ('HealthConfig', 'sweep_every'): 'health_sweep_every',
              ('HealthConfig', 'variance_floor'): 'health_variance_floor'}


def _rows_read(tree: ast.AST) -> set[str]:
    """Names x of every ``P.x`` in a tree."""
    return {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)
            and isinstance(n.value, ast.Name) and n.value.id == 'P' and n.attr in pt.SPEC_BY_NAME}


def _names_used(tree: ast.AST) -> set[str]:
    return ({n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
            | {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)})


def _helper_reads() -> dict[str, set[str]]:
    """Function name → the rows it reads (the helpers' top-level functions, and the helpers
    they call, transitively)."""
    out: dict[str, set[str]] = {}
    calls: dict[str, set[str]] = {}
    for path in HELPERS:
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.FunctionDef):
                out[node.name] = _rows_read(node)
                calls[node.name] = _names_used(node)
    changed = True
    while changed:
        changed = False
        for name, used in calls.items():
            more = set().union(*(out[h] for h in used & set(out) if h != name)) - out[name]
            if more:
                out[name] |= more
                changed = True
    return out


def read_by(node: str) -> set[str]:
    """The rows a node's code reads: ``P.x`` in its module and in the helpers it calls."""
    tree = ast.parse(NODE_MODULES[node].read_text())
    helpers = _helper_reads()
    rows = _rows_read(tree)
    for name in _names_used(tree) & set(helpers):
        rows |= helpers[name]
    return rows


@pytest.mark.parametrize('node', [SOFTCORE, ACCELERATOR, EXTRACTOR])
def test_each_node_declares_exactly_what_its_code_reads(node: str) -> None:
    read = read_by(node) | UNREAD.get(node, set())
    declared = set(pt.names_for(node))
    assert declared - read == set(), f'{node} declares but never reads these'
    assert read - declared == set(), f'{node} reads but does not declare these'


def test_every_row_is_read_by_some_node() -> None:
    read = set().union(*(read_by(n) | UNREAD.get(n, set()) for n in pt.NODES))
    assert read == set(pt.SPEC_BY_NAME)


def test_docs_table_is_the_generated_one() -> None:
    text = (ROOT / 'docs' / 'interface.md').read_text(encoding='utf-8')
    assert pt.rewrite_docs(text) == text, 'docs/interface.md is out of date: run make docs'
    assert pt.main(['--check', str(ROOT / 'docs' / 'interface.md')]) == 0


def test_docs_table_has_one_line_per_row_and_detects_a_change(tmp_path: Path) -> None:
    table = pt.markdown_table().splitlines()
    assert len(table) == 2 + len(pt.SPECS)
    assert table[2 + pt.SPECS.index(P.range_std)].startswith(
        '| `range_std` | float | 0.1 | [1e−6, 100] | m | softcore |  |')
    assert '| `fov` | float | 2π | [0.001, 2π] | rad |' in pt.markdown_table()
    doc = tmp_path / 'interface.md'
    doc.write_text(f'# x\n\n{pt.MARKER}\n| stale |\n|---|\n\nafter\n', encoding='utf-8')
    assert pt.main(['--check', str(doc)]) == 1
    assert pt.main([str(doc)]) == 0
    assert pt.main(['--check', str(doc)]) == 0
    assert doc.read_text(encoding='utf-8').endswith(pt.markdown_table() + '\nafter\n')


def test_rewrite_needs_the_marker() -> None:
    with pytest.raises(ConfigError, match='the document must hold the line'):
        pt.rewrite_docs('# no table here\n')


@pytest.mark.parametrize('path', sorted(CORE_CONFIGS))
def test_core_configs_take_their_defaults_from_the_table(path: Path) -> None:
    cls_name = CORE_CONFIGS[path]
    cls = next(n for n in ast.parse(path.read_text()).body
               if isinstance(n, ast.ClassDef) and n.name == cls_name)
    checked = 0
    for stmt in cls.body:
        if not (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)):
            continue
        row = FIELD_ROWS.get((cls_name, stmt.target.id), stmt.target.id)
        if row not in pt.SPEC_BY_NAME or (cls_name, stmt.target.id) in NOT_FROM_THE_TABLE:
            continue
        assert stmt.value is not None and ast.unparse(stmt.value) == f'P.{row}.default', \
            f'{cls_name}.{stmt.target.id} must default to P.{row}.default'
        checked += 1
    assert checked >= 3


def test_core_defaults_equal_the_table() -> None:
    from ekf_fpga_slam.accelerator.config import AcceleratorConfig
    from ekf_fpga_slam.accelerator.health import HealthConfig
    from ekf_fpga_slam.frontend.extractor import ExtractorConfig
    from ekf_fpga_slam.softcore.config import SoftCoreConfig
    v = Values()
    noise = {n: v[pt.SPEC_BY_NAME[n]] for n in ('range_std', 'bearing_std', 'v_std',
                                                   'omega_std')}
    assert pt.softcore_config(v) == SoftCoreConfig(**noise)  # type: ignore[arg-type]
    assert pt.accelerator_config(v) == AcceleratorConfig()
    assert pt.health_config(v) == HealthConfig()
    assert pt.extractor_config(v) == ExtractorConfig()
    assert pt.softcore_config(v).max_range == math.inf  # max_range 0 means unbounded


def test_cli_defaults_come_from_the_table() -> None:
    args = build_parser().parse_args(['accel-report', '--features', '1'])
    assert (args.pes, args.buffer, args.banks, args.clock_mhz, args.rate_hz, args.schedule) \
        == (P.pes.default, P.buffer.default, P.banks.default, P.clock_mhz.default,
            P.rate_hz.default, P.schedule.default)
    with pytest.raises(SystemExit):
        build_parser().parse_args(['replay', 'b', '--record', 'o', '--backend', 'gpu'])


def test_rows_are_consistent() -> None:
    for p in pt.SPECS:
        assert p.name and p.description and p.nodes <= set(pt.NODES), p
        assert p.check(p.default) == p.default, p
        if isinstance(p.default, str):
            assert p.low is None and p.high is None
        elif not isinstance(p.default, bool):
            assert p.low is not None and p.high is not None and not p.choices, p


@pytest.mark.parametrize(('values', 'node', 'match'), [
    ({'range_std': -1.0}, None, r'range_std must be in \[1e-06, 100.0\], not -1.0'),
    ({'pes': 0}, ACCELERATOR, r'pes must be in \[1, 64\], not 0'),
    ({'precision': 'float16'}, None, r"precision must be one of \['float32', 'float64'\], "
                                     r"not 'float16'"),
    ({'pes': 2.5}, None, r'pes must be an integer, not 2.5'),
    ({'autostart': 1}, SOFTCORE, r'autostart must be a bool, not 1'),
    ({'sensor_x': math.nan}, SOFTCORE, r'sensor_x must be finite, not nan'),
    ({'map_period_s': 1.0}, SOFTCORE, r"names must be among softcore's parameters .* not "
                                      r"\['map_period_s'\]"),
    ({'no_such': 1.0}, None, r"names must be among the parameters .* not \['no_such'\]"),
])
def test_values_refuse(values: dict[str, object], node: str | None, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        Values(values, node)


def test_values_read_only_the_nodes_rows() -> None:
    v = Values({'sensor_x': 1}, SOFTCORE)
    assert v[P.sensor_x] == 1.0 and isinstance(v[P.sensor_x], float)
    assert v[P.range_std] == P.range_std.default
    with pytest.raises(ConfigError, match=r'pes must be a parameter of softcore'):
        v[P.pes]
    assert v.replace(sensor_x=2.0)[P.sensor_x] == 2.0 and v[P.sensor_x] == 1.0
    assert set(v.as_dict()) == pt.names_for(SOFTCORE)


def test_cross_field_rules_stay_with_the_cores() -> None:
    with pytest.raises(ConfigError, match=r'tentative_window must be >= tentative_hits = 4, '
                                          r'not 2'):
        pt.softcore_config(Values({'tentative_hits': 4, 'tentative_window': 2}))
    with pytest.raises(ConfigError, match=r'min_diameter must be < max_diameter'):
        pt.extractor_config(Values({'min_diameter': 0.5, 'max_diameter': 0.4}, EXTRACTOR))


def test_table_module_imports_no_ros_and_no_core() -> None:
    tree = ast.parse((PKG / 'parameters.py').read_text())
    top = [n for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom)]
    modules = {a.name for n in top if isinstance(n, ast.Import) for a in n.names} | \
        {n.module or '' for n in top if isinstance(n, ast.ImportFrom)}
    assert not any(m.startswith(('rclpy', 'rcl_interfaces')) for m in modules)
    assert {m for m in modules if m.startswith('ekf_fpga_slam')} == {'ekf_fpga_slam.errors'}


def test_replay_domain_ids_are_dds_domains_and_high_ones_are_warned_about(
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
        tmp_path: Path) -> None:
    assert build_parser().parse_args(['replay', 'b', '--record', 'o', '--domain-id',
                                      '232']).domain_id == 232
    with pytest.raises(SystemExit):
        build_parser().parse_args(['replay', 'b', '--record', 'o', '--domain-id', '233'])
    assert 'must be an integer in 0..232 (a DDS domain), not' in capsys.readouterr().err
    from ekf_fpga_slam.nodes import replay
    monkeypatch.setattr(replay, 'run_replay', lambda cfg: (_ for _ in ()).throw(
        RuntimeError('stop here')))
    monkeypatch.setattr(replay.signal, 'signal', lambda *a: None)
    for domain, warned in (('137', True), ('101', False)):
        args = build_parser().parse_args(['replay', str(tmp_path / 'b'), '--record',
                                          str(tmp_path / 'o'), '--domain-id', domain])
        monkeypatch.setenv('ROS_DOMAIN_ID', '0')
        replay.cli_replay(args)
        err = capsys.readouterr().err
        assert ("ROS_DOMAIN_ID 137 is above 101: its DDS ports lie in Linux's ephemeral port "
                'range' in err) == warned, err
