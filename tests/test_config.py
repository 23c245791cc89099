"""util.config_parser: a script's flags built from its config dataclass (fields made with util.arg)."""
from dataclasses import asdict, dataclass

import pytest

import kitting_demo
import util
from util import arg


@dataclass
class Demo:
    out: str = arg(None, 'a folder', required=True)
    n: int = arg(3, 'a count', bound=util.int_in(1, 5), aliases=('--N',))
    steps: int = arg(None, 'steps', bound=util.positive_int)
    mode: str = arg('a', 'a mode', choices=['a', 'b'])
    runs: list = arg(None, 'runs', factory=list, nargs='*', metavar='RUN')
    on: bool = arg(True, 'on by default')
    off: bool = arg(False, 'off by default')


def test_flags_from_a_dataclass():
    ap = util.config_parser(Demo, presets={'small': {'steps': 2}, 'big': {'steps': 9}}, prog='demo.py')
    assert Demo(**vars(ap.parse_args(['--out', 'o']))) == Demo(out='o')      # steps: None until --preset fills it
    cfg = Demo(**vars(ap.parse_args(['--out', 'o', '--N', '5', '--steps', '4', '--mode', 'b', '--runs', 'x', 'y',
                                     '--no-on', '--off'])))
    assert asdict(cfg) == dict(out='o', n=5, steps=4, mode='b', runs=['x', 'y'], on=False, off=True)
    text = ' '.join(ap.format_help().split())
    for want in ('--out OUT a folder (required)', '--n N, --N N a count (default: 3)',
                 'steps (default: from --preset; small: 2, big: 9)', '--runs [RUN ...] runs (default: none)',
                 '--on, --no-on on by default (default: on)', '--off off by default (default: off)'):
        assert want in text
    for argv, want in ((['--n', '7'], "demo.py: argument --n/--N: must be an integer >= 1 and <= 5, got '7'"),
                       ([], 'demo.py: the following arguments are required: --out'),
                       (['--out', 'o', '--mode', 'c'], "demo.py: argument --mode: invalid choice: 'c'")):
        with pytest.raises(SystemExit) as e:
            ap.parse_args(argv)
        assert e.value.code.startswith(want)


def test_kitting_counts_keep_their_old_flags():
    ap = kitting_demo.build_parser()
    new = vars(ap.parse_args(['--out', 'o', '--goal-boxes', '2', '--distractors', '1']))
    assert vars(ap.parse_args(['--out', 'o', '--K', '2', '--M', '1'])) == new
    assert (new['goal_boxes'], new['distractors']) == (2, 1)
