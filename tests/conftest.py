"""A test module's BACKGROUND (a reproduce.py command line without --root) runs in a temporary root while the
other tests run, started by the xdist controller (its roots handed to the workers in PIPELINES) or, without xdist,
after collection; the `background` fixture waits for it. What still runs at the end is killed."""
import contextlib
import glob
import importlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import pytest

# One torch (OpenMP) thread per test process and per script it starts: two xdist workers and the pipelines'
# jobs already share the cores. A test that needs more threads asks for them (tests/test_memory_format.py).
os.environ['OMP_NUM_THREADS'] = '1'

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HERE = os.path.dirname(os.path.abspath(__file__))
PIPELINES = 'PIPELINES'       # the environment variable that hands the controller's roots to xdist workers


class Pipeline:
    """A BACKGROUND command running in `root`: its stdout.txt, stderr.txt and, once it ended, its exit status rc."""

    def __init__(self, root):
        self.root, self.t0 = root, time.time()

    @classmethod
    def start(cls, name, argv):
        root = tempfile.mkdtemp(prefix=name + '_')
        cmd = '"$@" > "$0/stdout.txt" 2> "$0/stderr.txt"; echo $? > "$0/rc.tmp"; mv "$0/rc.tmp" "$0/rc"'
        proc = subprocess.Popen(['sh', '-c', cmd, root, sys.executable, *argv, '--root', os.path.join(root, 'run')],
                                cwd=ROOT, start_new_session=True)
        with open(os.path.join(root, 'pgid'), 'w') as f:
            f.write(str(proc.pid))
        return cls(root)

    def kill(self):
        with contextlib.suppress(OSError, ValueError):            # the pipeline and its jobs
            os.killpg(int(open(os.path.join(self.root, 'pgid')).read()), signal.SIGKILL)

    def result(self, timeout):
        """(its root, stdout, seconds) once it ended with status 0; else the test fails with its output's end."""
        rc_path = os.path.join(self.root, 'rc')
        while not os.path.exists(rc_path) and time.time() - self.t0 < timeout:
            time.sleep(0.5)
        if not os.path.exists(rc_path):
            self.kill()
        rc = open(rc_path).read().strip() if os.path.exists(rc_path) else f'none after {timeout} s'
        out, err = (open(os.path.join(self.root, f)).read() for f in ('stdout.txt', 'stderr.txt'))
        assert rc == '0', f'exit status {rc}\n' + out[-3000:] + err[-3000:]
        return os.path.join(self.root, 'run'), out, time.time() - self.t0


_started = {}      # module name -> Pipeline, of the pipelines this process started
_given = {}        # module name -> Pipeline, those the xdist controller started


def is_worker(config):
    return hasattr(config, 'workerinput')


def is_controller(config):
    return bool(getattr(config.option, 'numprocesses', None)) and not is_worker(config)


@pytest.hookimpl(tryfirst=True)
def pytest_sessionstart(session):
    """The xdist controller: start the BACKGROUND of each test module under the session's paths, for the workers."""
    config = session.config
    if is_worker(config) and PIPELINES in os.environ:
        _given.update({k: Pipeline(v) for k, v in json.loads(os.environ[PIPELINES]).items()})
    if not is_controller(config):
        return
    paths = [os.path.abspath(str(a).split('::')[0]) for a in config.args] or [HERE]
    for path in sorted(glob.glob(os.path.join(HERE, 'test_*.py'))):
        if not any(path == p or path.startswith(p.rstrip(os.sep) + os.sep) for p in paths):
            continue
        name = os.path.basename(path)[:-3]
        if 'BACKGROUND' in open(path).read():
            argv = getattr(importlib.import_module(name), 'BACKGROUND', None)
            if argv is not None:
                _started[name] = Pipeline.start(name, argv)
    os.environ[PIPELINES] = json.dumps({k: p.root for k, p in _started.items()})


def pytest_collection_finish(session):
    """Without xdist: start the BACKGROUND command of every module with a selected test that uses `background`."""
    if is_worker(session.config) or is_controller(session.config):
        return
    for item in session.items:
        mod = getattr(item, 'module', None)
        argv = getattr(mod, 'BACKGROUND', None)
        if argv is None or mod.__name__ in _started or 'background' not in item.fixturenames:
            continue
        _started[mod.__name__] = Pipeline.start(mod.__name__, argv)


def pytest_sessionfinish(session, exitstatus):
    for p in _started.values():
        p.kill()
        shutil.rmtree(p.root, ignore_errors=True)


@pytest.fixture(scope='module')
def background(request):
    """The requesting module's BACKGROUND pipeline (a Pipeline: .result(timeout))."""
    name = request.module.__name__
    return _given.get(name) or _started[name]


def run_script(argv, cwd=ROOT, env=None, timeout=600):
    """`python script.py args` in a session of its own, as subprocess.run(capture_output=True, text=True) runs it;
    on a time-out its process group is killed. `env`: variables to set in the child."""
    proc = subprocess.Popen([sys.executable, *map(str, argv)], cwd=cwd, env={**os.environ, **(env or {})},
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.returncode is None:
            kill_group(proc)
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def assert_figure(path, min_wh=(64, 64)):
    """`path` is a PNG of at least `min_wh` px (width, height) that is not blank: more than one colour, and
    no one colour covering all but a sliver of it (a figure whose axes or images were never drawn)."""
    from PIL import Image
    with Image.open(path) as im:
        assert im.format == 'PNG', (path, im.format)
        assert im.size[0] >= min_wh[0] and im.size[1] >= min_wh[1], (path, im.size)
        colours = im.convert('RGB').getcolors(maxcolors=1 << 24)
    top = max(n for n, _ in colours)
    assert len(colours) > 1 and top < 0.995 * im.size[0] * im.size[1], (path, len(colours), top)


HANG_S = 60          # a fault must end its process within this many seconds
TINY = ['--textures', '10', '--image-size', '32', '--wrist-size', '16', '--shard-size', '3', '--quiet']


def start(cmd):
    """Popen `cmd` in the repository, in a session of its own, its stderr piped."""
    return subprocess.Popen([str(c) for c in cmd], cwd=ROOT, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def kill_group(proc):
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()


def finish(proc):
    """The stderr of `proc` once it ended within HANG_S seconds (a hang fails the test); then its group is killed."""
    try:
        return proc.communicate(timeout=HANG_S)[1]
    finally:
        kill_group(proc)


@contextlib.contextmanager
def within(seconds=HANG_S):
    """A TimeoutError when the block runs longer than `seconds`: a hang in this process."""
    def expire(signum, frame):
        raise TimeoutError(f'still running after {seconds} s: a hang')
    old = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def one_line(text):
    """The single non-empty line of `text`, no traceback."""
    lines = [line for line in str(text).splitlines() if line.strip()]
    assert 'Traceback' not in str(text) and len(lines) == 1, text
    return lines[0]


def children(pid):
    out = []                                        # of every thread
    for f in glob.glob(f'/proc/{pid}/task/*/children'):
        with contextlib.suppress(OSError):          # the thread ended between the listing and the read
            out += [int(c) for c in open(f).read().split()]
    return out


def descendants(pid):
    return [d for c in children(pid) for d in [c, *descendants(c)]]


def alive(pid):
    """True while `pid` runs (a zombie counts as ended)."""
    try:
        return open(f'/proc/{pid}/stat').read().rsplit(')', 1)[1].split()[0] != 'Z'
    except FileNotFoundError:
        return False


def wait_for(cond, timeout=600):
    """Poll `cond` until true (a loaded machine starts processes slowly) or for `timeout` s -> cond()."""
    deadline = time.time() + timeout
    while not cond() and time.time() < deadline:
        time.sleep(0.05)
    return cond()


def shards(folder):
    return sorted(f for f in os.listdir(folder) if f.startswith('shard_')) if os.path.isdir(folder) else []
