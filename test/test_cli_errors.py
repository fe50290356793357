"""Bad arguments, overrides and bags: one line on stderr, exit code 2, nothing started, no traceback."""

from __future__ import annotations

import pytest
from conftest import REPO

from dynoslam_common.parameters import ParameterError, check_override
from dynoslam_tools.cli import main

BAD_COMMANDS = {
    ('replay', 'no/such/bag'): 'no such bag directory',
    ('replay', 'bags/sample', '--rate', 'nan'): "'nan' is not a finite number",
    ('replay', 'bags/sample', '--rate', '0'): '0 is not > 0',
    ('replay', 'bags/sample', '--rate', '-1'): '-1 is not > 0',
    ('launch', '--rate', '0'): '0 is not > 0',
    ('launch', '-p', 'hsfm_sim.num_pedestrians:=abc'): "'abc' is not an integer",
    ('launch', '-p', 'hsfm_sim.num_pedestrians:=-3'): '-3 is below -1',
    ('launch', '-p', 'hsfm_sim.num_pedestrianz:=3'): "did you mean 'num_pedestrians'?",
    ('launch', '-p', 'dynamic_slm.window_steps:=3'): "did you mean 'dynamic_slam'?",
    ('launch', '--no-planner', '-p', 'mpc_planner.rate:=5.0'): 'which this launch does not start',
    ('launch', '-p', 'hsfm_sim.seed'): 'is not NODE.PARAM:=VALUE',
    ('evaluate', '--episodes', '0'): '0 is not >= 1',
    ('evaluate', '--miss-probability', '1.5'): 'not a probability',
    ('closed-loop', '--confidence', '1.5'): '1.5 is not a probability in (0, 1)',
    ('closed-loop', '--perception', 'ground_truth', '--association', 'none'): 'needs --perception slam',
    ('launch', '-p', 'dynamic_slam.association:=nope'): "'nope' is not one of ids, none",
    ('bench', 'backend', '--steps', '-2'): '-2 is not >= 1',
    ('bag', 'repair', 'no/such/bag'): 'no such bag directory',
    ('record', '-o', 'bags/sample'): 'exists already',
}


@pytest.mark.parametrize('argv', list(BAD_COMMANDS), ids=' '.join)
def test_a_bad_argument_is_one_line_and_exit_code_2(argv, capsys, monkeypatch) -> None:
    monkeypatch.chdir(REPO)
    try:
        code = main(list(argv))
    except SystemExit as stop:  # argparse's own usage errors
        code = stop.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert BAD_COMMANDS[argv] in err and 'Traceback' not in err
    assert err.strip().splitlines()[-1].startswith('dynoslam')


def test_overrides_are_typed_as_the_node_defaults() -> None:
    assert check_override('hsfm_sim', 'max_duration', '25') == 25.0  # an int for a float: ROS would refuse it
    assert check_override('dynamic_slam', 'initial_pose', '[1, 2, 0.5]') == [1.0, 2.0, 0.5]
    assert check_override('dynamic_slam', 'motion_prior', 'learned') == 'learned'
    assert check_override('hsfm_sim', 'autopilot', 'false') is False
    for node, name, text in [
        ('hsfm_sim', 'max_duration', 'nan'),
        ('hsfm_sim', 'miss_probability', '1.5'),
        ('hsfm_sim', 'autopilot', '3'),
        ('dynamic_slam', 'initial_pose', '[1, 2]'),
        ('dynamic_slam', 'window_steps', '2.5'),
    ]:
        with pytest.raises(ParameterError, match=f'{node}.{name}'):
            check_override(node, name, text)


def test_an_unexpected_failure_is_one_line_unless_debug(capsys, monkeypatch) -> None:
    def broken(_args) -> int:
        raise RuntimeError('The first sentence.\nThe second, advice.')

    monkeypatch.setattr('dynoslam_tools.cli.cmd_bag_repair', broken)  # bound when main builds the parser
    assert main(['bag', 'repair', 'x']) == 1
    err = capsys.readouterr().err
    assert err.strip() == (
        'dynoslam bag repair: error: RuntimeError: The first sentence. (run with --debug for the traceback)'
    )
    with pytest.raises(RuntimeError):
        main(['bag', 'repair', 'x', '--debug'])


def test_the_domain_probe_time_comes_from_its_setting_and_is_checked() -> None:
    """DYNOSLAM_DOMAIN_PROBE_S lengthens the probe on a slow machine; a bad value is a usage error, not a hang."""
    import pytest

    from dynoslam_tools.domain_probe import DEFAULT_PROBE_S, probe_timeout_s

    assert probe_timeout_s({}) == DEFAULT_PROBE_S
    assert probe_timeout_s({'DYNOSLAM_DOMAIN_PROBE_S': '7.5'}) == 7.5
    for bad in ('0', '-1', 'nan', 'inf', 'abc'):
        with pytest.raises(ValueError, match='DYNOSLAM_DOMAIN_PROBE_S'):
            probe_timeout_s({'DYNOSLAM_DOMAIN_PROBE_S': bad})


def test_a_page_names_its_command_without_the_machine_s_output_directory() -> None:
    from dynoslam_tools.arguments import page_command

    assert page_command(['soak', '--minutes', '30', '--out', '/tmp/x', '--write', 'p.md']) == (
        'dynoslam soak --minutes 30 --write p.md'
    )
    assert page_command(['graph-eval', '--out=/tmp/y', '--episodes', '5']) == 'dynoslam graph-eval --episodes 5'


def test_a_page_names_the_arguments_main_ran_and_only_while_it_runs(tmp_path, monkeypatch) -> None:
    import sys

    from dynoslam_tools.arguments import invocation
    from dynoslam_tools.cli import main

    monkeypatch.setattr(sys, 'argv', ['pytest', '-q'])
    page = tmp_path / 'speed.md'
    argv = ['bench', 'sim', '--steps', '50', '--pedestrians', '2', '--write', str(page)]
    assert main(argv) == 0
    assert f'Written by `dynoslam {" ".join(argv)}`' in page.read_text()  # not pytest's command line
    assert invocation() == ['-q']  # after main: the process's own arguments again


def test_the_backend_waits_for_every_reader_of_its_outputs_before_its_first_estimate() -> None:
    """The recorders, the predictor and the planner (its CVM fallback reads slam/pedestrians): without the planner
    in the count, the backend could start on the recorder and the planner before it had matched the predictor."""
    from argparse import Namespace

    from dynoslam_tools.cli import _backend_readers

    graph = Namespace(no_predictor=False, no_planner=False)
    assert _backend_readers(graph, {}, 1) == 3 and _backend_readers(graph, {}, 0) == 2
    assert _backend_readers(graph, {'mpc_planner': {'cvm_fallback': False}}, 1) == 2  # reads slam/robot_pose only
    assert _backend_readers(Namespace(no_predictor=False, no_planner=True), {}, 1) == 2
    assert _backend_readers(Namespace(no_predictor=True, no_planner=False), {}, 1) == 1  # its markers: recorder only


def test_with_a_planner_the_simulator_waits_for_its_first_command() -> None:
    """The autopilot drives only a launch without a planner (else it drove the first tick blind)."""
    from argparse import Namespace

    from dynoslam_tools.cli import _sim_parameters

    def launch(**flags: bool) -> Namespace:
        return Namespace(seed=6001, rate=1.0, association='none', **{'no_backend': False, 'no_predictor': False,
                                                                     'no_planner': False, **flags})

    assert _sim_parameters(launch(), 1)['autopilot'] is False
    assert _sim_parameters(launch(no_planner=True), 1)['autopilot'] is True
    assert _sim_parameters(launch(no_backend=True), 0)['autopilot'] is True
    assert _sim_parameters(launch(), 1)['start_after_sensor_subscribers'] == 2
