"""The on-disk grasp dataset (docs/data.md): writer (used by collect.py) and reader.

A folder holds config.json (collect.py's config, and once every shard is there the data's `fingerprint`),
shard_00000.npz, ... (zips of .npy arrays with fixed timestamps, so the same samples give the same bytes; each
carries its identity, and the reader refuses a shard of another dataset), contact_sheet.png and .lock.

    ds = GraspDataset(DIR); len(ds); s = ds[i]; ds.meta; ds.arrays(['grasp_px'])
"""
import hashlib
import io
import json
import os
import re
import zipfile

import numpy as np

from util import InputError, atomic_writer, read_json

CONFIG_NAME = 'config.json'
# of SAMPLE_KEYS and the shard layout (2: the identity entry); a reader refuses any other
FORMAT_VERSION = 2

# Per-sample arrays of a shard, the sample axis first (their shapes and meanings: docs/data.md)
SAMPLE_KEYS = ('grasp_rgb', 'grasp_seg', 'place_rgb', 'place_seg', 'wrist_rgb', 'wrist_seg', 'grasp_px',
               'place_px', 'wrist_px', 'object_id', 'episode_seed', 'step', 'light', 'grasp_point',
               'place_point', 'object_dims', 'object_texture', 'place_tries')
# Per-shard counters (shape (1,)): samples discarded while collecting the shard.
SHARD_STATS = ('rejected_wrist', 'rejected_hidden', 'escaped_objects', 'episodes')
IDENTITY_KEY = 'identity'   # (1,) str: the JSON of shard_identity


class DatasetError(InputError, RuntimeError):
    """A dataset folder or file that cannot be read; the message names it and says what to do."""


def write_npz(path, arrays):
    """Atomically write a dict of arrays as a deterministic compressed .npz."""
    def write(tmp):
        with zipfile.ZipFile(tmp, 'w', compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
            for name in sorted(arrays):
                info = zipfile.ZipInfo(name + '.npy', date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.ascontiguousarray(arrays[name]), allow_pickle=False)
                zf.writestr(info, buf.getvalue())
    atomic_writer(path, write)


FINGERPRINT_KEY = 'fingerprint'      # of config.json: the data's hash, written once the shards are all there
RECORD_KEYS = (FINGERPRINT_KEY,)     # what config.json records of the data, not of the command


def config_hash(meta):
    """SHA-1 of a dataset's config (the content of its config.json but RECORD_KEYS): names the dataset
    a shard is of."""
    meta = {k: v for k, v in meta.items() if k not in RECORD_KEYS}
    return hashlib.sha1(json.dumps(meta, sort_keys=True).encode()).hexdigest()


def fingerprint(ds):
    """SHA-256 over every shard's sample arrays, shard by shard in order, each array by its name, dtype, shape
    and bytes: equal for equal samples, whatever the worker count, zip compression or file times."""
    h = hashlib.sha256()
    for k in range(len(ds.sizes)):
        arrays = ds.shard(k)
        for key in sorted(SAMPLE_KEYS):
            a = np.ascontiguousarray(arrays[key])
            h.update(f'{key} {a.dtype.str} {a.shape}\n'.encode())
            h.update(a.tobytes())
    return h.hexdigest()


def shard_identity(meta, k):
    """What shard k of the dataset with config `meta` is: its split, dataset seed, index, image sizes
    and the config hash."""
    return {'split': meta.get('split'), 'seed': meta.get('seed'), 'shard': k,
            'image_size': meta.get('image_size'), 'wrist_size': meta.get('wrist_size'),
            'config': config_hash(meta)}


def write_shard(root, k, arrays, meta):
    """Write shard k of the dataset with config `meta` into `root`: its arrays and its identity."""
    identity = np.array([json.dumps(shard_identity(meta, k), sort_keys=True)])
    write_npz(shard_path(root, k), {**arrays, IDENTITY_KEY: identity})


BAD_FILE = (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError, zipfile.LargeZipFile)


def corrupt(path, e):
    return DatasetError(f'{path}: truncated or corrupt ({type(e).__name__}: {e}). Delete this file '
                        f'and rerun the same collect.py command to regenerate it.')


def read_npz(path, keys=None):
    """The arrays `keys` (default: all) of an .npz; a missing, truncated or corrupt file raises DatasetError
    naming it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in (z.files if keys is None else keys)}
    except FileNotFoundError:
        raise DatasetError(f'{path}: missing. Rerun the collect.py command that made this folder '
                           f'to finish it.') from None
    except BAD_FILE as e:
        raise corrupt(path, e) from None


def read_identity(path, identity=None):
    """The identity dict of the shard at `path` (from its identity entry, read from the file unless given)."""
    if identity is None:
        identity = read_npz(path, [IDENTITY_KEY])[IDENTITY_KEY]
    try:
        have = json.loads(str(identity[0]))
    except (ValueError, TypeError, IndexError) as e:
        raise corrupt(path, e) from None
    if not isinstance(have, dict):
        raise corrupt(path, TypeError(f'identity {have!r}'))
    return have


def shard_indices(root):
    """The sorted indices k of the shard files ROOT/shard_<k>.npz there are ([] without the folder)."""
    return sorted(int(f[6:11]) for f in os.listdir(root) if re.fullmatch(r'shard_\d{5}\.npz', f)) \
        if os.path.isdir(root) else []


def _shown(key, v):
    """An identity value in a message: a config hash by its first 8 digits."""
    return v[:8] if key == 'config' and isinstance(v, str) else v


def config_changed(root, meta, ks, command=None):
    """The DatasetError blaming ROOT/config.json (of config `meta`) where its shards `ks` (indices) agree with
    each other on the dataset they are of, each is the shard of its index, and they differ from the file;
    else None. Two or more such shards say the file was edited; one alone cannot tell that from a shard
    copied in from another dataset, and the message names both causes. `command`: collect.py's config,
    named where the shards are of it."""
    ids = {k: read_identity(shard_path(root, k)) for k in ks}
    of = lambda d: {key: v for key, v in d.items() if key != 'shard'}
    first, want = next(iter(ids.values()), None), of(shard_identity(meta, 0))
    if first is None or any(of(i) != of(first) or i.get('shard') != k for k, i in ids.items()) \
            or of(first) == want:
        return None
    cfg_path = os.path.join(root, CONFIG_NAME)
    diff = [key for key in want if first.get(key) != want[key]]
    if len(ids) == 1:
        differ = ', '.join(f'{key} (the shard\'s {_shown(key, first.get(key))!r}, the file\'s '
                           f'{_shown(key, want[key])!r})' for key in diff)
        return DatasetError(
            f'{cfg_path} and {shard_path(root, next(iter(ids)))}, its only shard, differ in {differ}. '
            f'Either the file was changed after the shard was written, or the shard was copied in from '
            f'another dataset; one shard cannot tell which, so do not delete anything until you know. If the '
            f'file was changed, restore it (rerun the collect.py command that made the folder: it names the '
            f'keys that differ); if the shard is another dataset\'s, delete it and rerun that command.')
    if command is not None and of(first) == of(shard_identity(command, 0)):
        keys = sorted(k for k in set(command) | set(meta) if command.get(k) != meta.get(k))
        differ = ', '.join(f'{k} (the shards\' {command.get(k)!r}, the file\'s {meta.get(k)!r})'
                           for k in keys if k not in RECORD_KEYS)
        return DatasetError(f'{cfg_path} was changed after its shards were written: they were collected with '
                            f'this command\'s config, which differs from the file in {differ}. Restore those '
                            f'keys in the file and rerun; the shards are fine.')
    return DatasetError(f'{cfg_path}: changed after its {len(ids)} shard(s) were written (they agree with '
                        f'each other and differ from it in {", ".join(diff)}). Restore the file: rerun the '
                        f'collect.py command that made the folder and it names the keys that differ. The '
                        f'shards are fine; do not delete them.')


def check_identity(path, k, meta, identity=None):
    """Refuse shard k at `path` unless it is of the dataset `meta` (its identity, read from the file
    unless given, equals shard_identity(meta, k)); the message names what differs."""
    have = read_identity(path, identity)
    want = shard_identity(meta, k)
    diff = [key for key in want if have.get(key) != want[key]]
    if diff:
        raise DatasetError(f'{path}: a shard of another dataset (' + ', '.join(
            f'{key} {_shown(key, have.get(key))!r} where this dataset has {_shown(key, want[key])!r}'
            for key in diff) + '). Delete it and rerun the same collect.py command to regenerate it.')


def shard_path(root, k):
    return os.path.join(root, f'shard_{k:05d}.npz')


def shard_sizes(grasps, shard_size):
    return [min(shard_size, grasps - s) for s in range(0, grasps, shard_size)]


class GraspDataset:
    """Reader of a collected dataset; usable as a torch Dataset (map-style).

    `max_cached_shards` bounds memory: decompressed shards are kept in an LRU
    cache (default: all of them).
    """

    def __init__(self, root, max_cached_shards=None):
        self.root = root
        cfg_path = os.path.join(root, CONFIG_NAME)
        if not os.path.isfile(cfg_path):
            raise DatasetError(f'{root}: not a dataset folder (no {CONFIG_NAME}). Make one with collect.py.')
        try:
            self.meta = read_json(cfg_path)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(f'{cfg_path}: unreadable ({e}). Delete the folder and rerun the collect.py '
                               f'command that made it.') from None
        if not isinstance(self.meta, dict) or not {'grasps', 'shard_size'} <= set(self.meta):
            raise DatasetError(f'{root}: not a dataset folder ({CONFIG_NAME} is not a collect.py config). '
                               f'Pass a folder made by collect.py.')
        version = self.meta.get('format_version')
        if version != FORMAT_VERSION:
            raise DatasetError(f'{root}: dataset format version {version}, this code reads version '
                               f'{FORMAT_VERSION}. Collect it again with this code\'s collect.py into a '
                               f'new folder.')
        self.sizes = shard_sizes(self.meta['grasps'], self.meta['shard_size'])
        missing = [shard_path(root, k) for k in range(len(self.sizes))
                   if not os.path.isfile(shard_path(root, k))]
        if missing:
            raise DatasetError(f'{root}: incomplete, {len(missing)} of {len(self.sizes)} shards missing '
                               f'(first: {os.path.basename(missing[0])}). Rerun the same collect.py '
                               f'command to finish it.')
        blame = config_changed(root, self.meta, range(len(self.sizes)))    # reads each shard's identity only
        if blame:
            raise blame
        for k in range(len(self.sizes)):
            check_identity(shard_path(root, k), k, self.meta)
        self.starts = np.cumsum([0] + self.sizes)
        self.max_cached = max_cached_shards or len(self.sizes)
        self._cache = {}

    def __len__(self):
        return int(self.starts[-1])

    def shard(self, k):
        """All arrays of shard k (decompressed, cached)."""
        if k in self._cache:
            self._cache[k] = self._cache.pop(k)            # most recently used last
            return self._cache[k]
        path = shard_path(self.root, k)
        arrays = read_npz(path)
        check_identity(path, k, self.meta, arrays.get(IDENTITY_KEY))
        while len(self._cache) >= self.max_cached:
            self._cache.pop(next(iter(self._cache)))
        self._cache[k] = arrays
        return arrays

    def __getitem__(self, i):
        if not -len(self) <= i < len(self):
            raise IndexError(f'sample {i} out of range for {len(self)} samples in {self.root}')
        i %= len(self)
        k = int(np.searchsorted(self.starts, i, side='right') - 1)
        arrays = self.shard(k)
        return {key: arrays[key][i - self.starts[k]] for key in SAMPLE_KEYS}

    def arrays(self, keys=SAMPLE_KEYS):
        """Stack `keys` over the whole dataset: dict of (N, ...) numpy arrays."""
        parts = [self.shard(k) for k in range(len(self.sizes))]
        return {key: np.concatenate([a[key] for a in parts]) for key in keys}

    def stats(self):
        """Totals of the per-shard collection counters (SHARD_STATS); reads only those small arrays."""
        parts = [read_npz(shard_path(self.root, k), SHARD_STATS) for k in range(len(self.sizes))]
        return {key: sum(int(a[key].sum()) for a in parts) for key in SHARD_STATS}
