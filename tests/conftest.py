"""The end-to-end pipelines start in the background as soon as the tests are collected.

A test module that defines BACKGROUND (a reproduce.py command line without --root) and has a selected
test using the `background` fixture gets its command started right after collection, in a temporary
root, so that it runs while the other tests do (its jobs and the unit tests share the cores); the
fixture then waits for it and hands over the root and the output. Whatever is still running when the
session ends is killed, and the roots are removed.
"""
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclass
class Pipeline:
    """A BACKGROUND command started by pytest_collection_finish, and where it writes."""
    proc: subprocess.Popen
    root: str
    t0: float

    def result(self, timeout):
        """(the run's root, its stdout, its seconds) once it ended with status 0; a failure or a run longer
        than `timeout` seconds fails the calling test with the end of its output."""
        try:
            self.proc.wait(timeout=max(1.0, timeout - (time.time() - self.t0)))
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        out, err = (open(os.path.join(self.root, f)).read() for f in ('stdout.txt', 'stderr.txt'))
        assert self.proc.returncode == 0, f'exit status {self.proc.returncode}\n' + out[-3000:] + err[-3000:]
        return os.path.join(self.root, 'run'), out, time.time() - self.t0


_started = {}      # module name -> Pipeline


def pytest_collection_finish(session):
    """Start the BACKGROUND command of every module with a selected test that uses `background`."""
    for item in session.items:
        mod = getattr(item, 'module', None)
        argv = getattr(mod, 'BACKGROUND', None)
        if argv is None or mod.__name__ in _started or 'background' not in item.fixturenames:
            continue
        root = tempfile.mkdtemp(prefix=mod.__name__ + '_')
        with open(os.path.join(root, 'stdout.txt'), 'w') as out, open(os.path.join(root, 'stderr.txt'), 'w') as err:
            proc = subprocess.Popen([sys.executable, *argv, '--root', os.path.join(root, 'run')], cwd=ROOT,
                                    stdout=out, stderr=err, start_new_session=True)
        _started[mod.__name__] = Pipeline(proc, root, time.time())


def pytest_sessionfinish(session, exitstatus):
    for p in _started.values():
        try:
            os.killpg(p.proc.pid, signal.SIGKILL)          # the pipeline and its jobs, if any are left
        except ProcessLookupError:
            pass
        p.proc.wait()
        shutil.rmtree(p.root, ignore_errors=True)


@pytest.fixture(scope='module')
def background(request):
    """The requesting module's BACKGROUND pipeline (a Pipeline: .result(timeout))."""
    return _started[request.module.__name__]


def run_script(argv, cwd=ROOT, env=None, timeout=600):
    """`python script.py args` (argv without the interpreter) as subprocess.run(capture_output=True, text=True)
    would run it, as a forked child of the session's jobserver (torch imported once for the session): a
    CompletedProcess with its returncode, stdout and stderr. `env`: variables to set in the child."""
    import jobserver
    with tempfile.TemporaryDirectory() as d:
        out, err = os.path.join(d, 'out'), os.path.join(d, 'err')
        job = jobserver.shared().start([sys.executable, *map(str, argv)], out, env, err=err, cwd=cwd)
        try:
            job.wait(timeout)
        finally:
            if job.returncode is None:
                os.killpg(job.pid, signal.SIGKILL)
                job.wait()
        return subprocess.CompletedProcess(argv, job.returncode, open(out).read(), open(err).read())
