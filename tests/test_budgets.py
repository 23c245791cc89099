"""The reference suite's size budgets that hold, so that they keep holding: in every module (tests/
excluded) lines of at most 110 characters and one statement a line, no module over 600 lines, model.py
within 350, the README within 120 lines and docs/ within 900."""
import ast
import glob
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULES = sorted(glob.glob(os.path.join(ROOT, '*.py')))


def lines(path):
    with open(path, encoding='utf-8') as f:
        return f.read().splitlines()


def statements_sharing_a_line(source):
    """Line numbers where a statement starts on a line of the one before it (`a; b`) or on its compound
    statement's header (`if x: y`)."""
    shared = set()
    for node in ast.walk(ast.parse(source)):
        for field in ('body', 'orelse', 'finalbody'):
            block = getattr(node, field, None)
            if not isinstance(block, list) or not block or not isinstance(block[0], ast.stmt):
                continue
            stub = len(block) == 1 and isinstance(block[0], ast.Expr) \
                and getattr(block[0].value, 'value', None) is ...
            if isinstance(node, ast.stmt) and field == 'body' and block[0].lineno == node.lineno and not stub:
                shared.add(block[0].lineno)
            shared.update(b.lineno for a, b in zip(block, block[1:]) if b.lineno <= a.end_lineno)
    return sorted(shared)


@pytest.mark.parametrize('path', MODULES, ids=os.path.basename)
def test_lines_of_at_most_110_characters(path):
    long = [i for i, line in enumerate(lines(path), 1) if len(line) > 110]
    assert not long, f'{path}: lines over 110 characters: {long}'


@pytest.mark.parametrize('path', MODULES, ids=os.path.basename)
def test_one_statement_a_line_and_at_most_600_lines(path):
    with open(path, encoding='utf-8') as f:
        source = f.read()
    assert len(source.splitlines()) <= 600, path
    shared = statements_sharing_a_line(source)
    assert not shared, f'{path}: two statements on lines {shared}'


def test_the_statement_check_can_fail():
    assert statements_sharing_a_line('a = 1; b = 2\n') == [1]
    assert statements_sharing_a_line('if a:\n    b = 1\n') == []
    assert statements_sharing_a_line('if a: b = 1\n') == [1]
    assert statements_sharing_a_line('class P:\n    def f(self): ...\n') == []


def test_model_py_within_350_lines():
    assert len(lines(os.path.join(ROOT, 'model.py'))) <= 350


def test_readme_and_docs_within_their_budgets():
    assert len(lines(os.path.join(ROOT, 'README.md'))) <= 120
    assert sum(len(lines(p)) for p in glob.glob(os.path.join(ROOT, 'docs', '*.md'))) <= 900
