"""checkpoint.py: a checkpoint read back with weights_only (an arbitrary pickle refused), a model rebuilt
from its saved config, older configs still loading."""
from dataclasses import asdict

import pytest
import torch

import checkpoint as C
import model as M


def test_load_checkpoint_weights_only(tmp_path):
    cfg = M.model_config('tiny', D=5)
    m = M.PixelEmbedder(cfg)
    torch.save({'model': m.state_dict(), 'model_config': asdict(cfg), 'step': 3}, tmp_path / 'c.pt')
    m2, ck = C.load_checkpoint(tmp_path / 'c.pt')
    assert m2.cfg == cfg and ck['step'] == 3 and not m2.training
    for a, b in zip(m.state_dict().values(), m2.state_dict().values()):
        assert torch.equal(a, b)
    # a pickled arbitrary object is refused by weights_only
    torch.save({'model': m.state_dict(), 'model_config': asdict(cfg), 'evil': M.ModelConfig()}, tmp_path / 'e.pt')
    with pytest.raises(C.CheckpointError, match=r'e\.pt: not a readable checkpoint \(UnpicklingError\)'):
        C.load_checkpoint(tmp_path / 'e.pt')


def test_checkpoint_without_stem_fields_loads_with_the_3x3_stem(tmp_path):
    """Checkpoints written before ModelConfig had stem_stride and stem_norm (all 3x3/2 stems with
    BatchNorm and ReLU) still load with those defaults."""
    cfg = M.model_config('tiny')                          # a 3x3/2 stem with BatchNorm and ReLU
    assert cfg.stem_stride == 2 and cfg.stem_norm
    m = M.PixelEmbedder(cfg)
    old = {k: v for k, v in asdict(cfg).items() if k not in ('stem_stride', 'stem_norm')}
    torch.save({'model': m.state_dict(), 'model_config': old}, tmp_path / 'old.pt')
    net, _ = C.load_checkpoint(tmp_path / 'old.pt')
    assert net.cfg == cfg
    quick = M.model_config('quick')                       # the linear patchify stem
    assert quick.stem_stride == 4 and not quick.stem_norm and len(M.Encoder(quick).stem) == 1
