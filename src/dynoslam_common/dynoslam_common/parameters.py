"""Node parameters declared from a package's YAML file of defaults (the single source of defaults)."""

from __future__ import annotations

import difflib
import math
from importlib import resources
from pathlib import Path
from typing import Any

import yaml
from rclpy.node import Node

from dynoslam_common.agent_ids import Association


def defaults_path(package: str, node_name: str) -> Path:
    """The YAML file of defaults of ``node_name``, shipped inside ``package`` as ``config/<node>.yaml``."""
    return Path(str(resources.files(package).joinpath('config', f'{node_name}.yaml')))


def load_defaults(package: str, node_name: str) -> dict[str, Any]:
    """The ``ros__parameters`` of ``node_name`` in its defaults file."""
    with defaults_path(package, node_name).open() as stream:
        return yaml.safe_load(stream)[node_name]['ros__parameters']


def declare_defaults(node: Node, package: str) -> dict[str, Any]:
    """Declare every parameter of the node's defaults file; return the values in effect (overrides applied)."""
    defaults = load_defaults(package, node.get_name())
    node.declare_parameters('', list(defaults.items()))
    return {name: node.get_parameter(name).value for name in defaults}


NODE_PACKAGES = {  # node name -> the package shipping its config/<node>.yaml of defaults
    'hsfm_sim': 'dynoslam_sim',
    'dynamic_slam': 'dynoslam_backend',
    'motion_predictor': 'dynoslam_predictor',
    'mpc_planner': 'dynoslam_planner',
}
COMMON_PARAMETERS = {'use_sim_time': False}  # declared by every rclpy node
CHOICES: dict[tuple[str, str], tuple[str, ...]] = {  # (node, parameter) -> the values a string parameter takes
    ('hsfm_sim', 'association'): tuple(Association),
    ('dynamic_slam', 'association'): tuple(Association),
}


class ParameterError(ValueError):
    """An override that the node would refuse or misread, in one line (with a "did you mean")."""


def _did_you_mean(name: str, known: list[str]) -> str:
    close = difflib.get_close_matches(name, known, n=1)
    return f'; did you mean {close[0]!r}?' if close else f' (known: {", ".join(sorted(known))})'


def _typed(node: str, name: str, default: Any, value: Any) -> Any:
    """``value`` as the type of ``default``, or ParameterError."""
    expected = {bool: 'a boolean', int: 'an integer', float: 'a number', str: 'a string'}.get(type(default), 'a list')
    wrong = ParameterError(f'{node}.{name}: {value!r} is not {expected} (default {default!r})')
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise wrong
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise wrong
        if value < min(default, 0):  # a negative default is the one sentinel below 0 (e.g. -1: from the seed)
            raise ParameterError(f'{node}.{name}: {value} is below {min(default, 0)} (default {default})')
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ParameterError(f'{node}.{name}: {value!r} is not a finite number (default {default!r})')
        if name.endswith('probability') and not 0.0 <= value <= 1.0:
            raise ParameterError(f'{node}.{name}: {value} is not a probability in [0, 1]')
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise wrong
        return value
    if isinstance(default, list):
        if not isinstance(value, list) or (default and len(value) != len(default)):
            raise ParameterError(f'{node}.{name}: {value!r} is not a list like {default!r}')
        return [_typed(node, f'{name}[{i}]', default[0], v) for i, v in enumerate(value)] if default else value
    return value


def check_choice(node: str, name: str, value: Any) -> Any:
    """``value`` if ``CHOICES`` allows it for the parameter (any value of a parameter without choices), else
    ParameterError; the launcher checks overrides with it, and the nodes their parameters."""
    choices = CHOICES.get((node, name))
    if choices is not None and value not in choices:
        raise ParameterError(f'{node}.{name}: {value!r} is not one of {", ".join(choices)}')
    return value


def check_override(node: str, name: str, text: str) -> Any:
    """The value of ``-p node.name:=text`` in the type of the node's default, or ParameterError.

    Checked against the node's YAML defaults before anything starts: the name (a typo is an error with the
    closest name), the type (parsed as YAML like ROS does, ints accepted for floats), integers not below
    ``min(default, 0)``, finite floats, probabilities in [0, 1], the ``CHOICES`` of a string.
    """
    if node not in NODE_PACKAGES:
        raise ParameterError(f'unknown node {node!r}{_did_you_mean(node, list(NODE_PACKAGES))}')
    defaults = {**COMMON_PARAMETERS, **load_defaults(NODE_PACKAGES[node], node)}
    if name not in defaults:
        raise ParameterError(f'{node} has no parameter {name!r}{_did_you_mean(name, list(defaults))}')
    try:
        value = yaml.safe_load(text) if text.strip() else text
    except yaml.YAMLError:
        value = text
    if isinstance(defaults[name], str) and not isinstance(value, str):
        value = text  # a string parameter takes the text as written
    return check_choice(node, name, _typed(node, name, defaults[name], value))
