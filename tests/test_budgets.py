"""The size budgets, so that they keep holding: in every module (tests/ excluded) lines of at most 110
characters, one statement a line, at most 600 lines; model.py within 350, README 120 and docs/ 900 lines."""
import ast
import glob
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def lines(path):
    with open(path, encoding='utf-8') as f:
        return f.read().splitlines()


def statements_sharing_a_line(source):
    """Line numbers where a statement starts on a line of the one before it (`a; b`) or on its compound
    statement's header (`if x: y`; a body of just `...` may)."""
    shared = set()
    for node in ast.walk(ast.parse(source)):
        for block in (getattr(node, f, None) for f in ('body', 'orelse', 'finalbody')):
            if not isinstance(block, list) or not block or not isinstance(block[0], ast.stmt):
                continue
            stub = len(block) == 1 and isinstance(block[0], ast.Expr) \
                and getattr(block[0].value, 'value', None) is ...
            on_header = isinstance(node, ast.stmt) and block is node.body and block[0].lineno == node.lineno
            if on_header and not stub:
                shared.add(block[0].lineno)
            shared.update(b.lineno for a, b in zip(block, block[1:]) if b.lineno <= a.end_lineno)
    return sorted(shared)


@pytest.mark.parametrize('path', sorted(glob.glob(os.path.join(ROOT, '*.py'))), ids=os.path.basename)
def test_short_lines_one_statement_a_line_and_at_most_600_lines(path):
    text = lines(path)
    assert len(text) <= 600, path
    assert not [i for i, line in enumerate(text, 1) if len(line) > 110], f'{path}: lines over 110 characters'
    assert not statements_sharing_a_line('\n'.join(text)), f'{path}: two statements on a line'


def test_the_statement_check_can_fail():
    cases = {'a = 1; b = 2\n': [1], 'if a:\n    b = 1\n': [], 'if a: b = 1\n': [1],
             'class P:\n    def f(self): ...\n': []}
    assert {source: statements_sharing_a_line(source) for source in cases} == cases


def test_model_py_readme_and_docs_within_their_budgets():
    assert len(lines(os.path.join(ROOT, 'model.py'))) <= 350
    assert len(lines(os.path.join(ROOT, 'README.md'))) <= 120
    assert sum(len(lines(p)) for p in glob.glob(os.path.join(ROOT, 'docs', '*.md'))) <= 900
