"""``python -m cvdeeppt.train.average``: the weight average of runs of one architecture."""
import pytest
import torch

from cvdeeppt.model import DeepPT
from cvdeeppt.train.average import average_weights, main
from cvdeeppt.weights import WeightsError, load_pretrained


def _write(path, seed, **config):
    torch.manual_seed(seed)
    model = DeepPT(**config)
    with torch.no_grad():  # every tensor differs between the files, batch-norm statistics included
        for v in model.state_dict().values():
            if v.is_floating_point():
                v.add_(torch.rand_like(v))
    torch.save({"config": model.config, "state_dict": model.state_dict()}, path)
    return model.state_dict()


def test_average_is_the_mean_of_every_float_tensor(tmp_path, capsys):
    a = _write(tmp_path / "a.pt", 0, channels=4, out_channels=8)
    b = _write(tmp_path / "b.pt", 1, channels=4, out_channels=8)
    main([str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--out", str(tmp_path / "soup" / "c.pt")])
    assert "sha256" in capsys.readouterr().out
    c = load_pretrained(path=tmp_path / "soup" / "c.pt").state_dict()  # loads strictly, as packaged weights do
    floats = [k for k in a if a[k].is_floating_point()]
    assert any("running_mean" in k for k in floats) and any(not a[k].is_floating_point() for k in a)
    assert all(not torch.equal(a[k], b[k]) for k in floats)  # so the mean is not either input
    for k in a:
        if a[k].is_floating_point():
            torch.testing.assert_close(c[k], (a[k] + b[k]) / 2)
        else:
            assert torch.equal(c[k], b[k])


def test_average_refuses_other_architectures_and_a_single_file(tmp_path, capsys):
    _write(tmp_path / "a.pt", 0, channels=4, out_channels=8)
    _write(tmp_path / "b.pt", 1, channels=8, out_channels=8)
    with pytest.raises(WeightsError, match="same architecture"):
        average_weights([tmp_path / "a.pt", tmp_path / "b.pt"], str(tmp_path / "c.pt"))
    with pytest.raises(ValueError, match="paths: expected at least two"):
        average_weights([tmp_path / "a.pt"], str(tmp_path / "c.pt"))
    (tmp_path / "bad.pt").write_bytes(b"not a weights file")
    with pytest.raises(WeightsError, match="not a Deep-PT weights file"):
        average_weights([tmp_path / "a.pt", tmp_path / "bad.pt"], str(tmp_path / "c.pt"))
    with pytest.raises(SystemExit):  # the command reports it as a usage error
        main([str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--out", str(tmp_path / "c.pt")])
    with pytest.raises(SystemExit):  # ... naming its own argument, not the function's parameter
        main([str(tmp_path / "a.pt"), "--out", str(tmp_path / "c.pt")])
    assert "argument weights: expected at least two weights files, got 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a folder as --out (a traceback from torch.save after the reading)
        main([str(tmp_path / "a.pt"), str(tmp_path / "a.pt"), "--out", str(tmp_path)])
    assert "argument --out: expected a file name" in capsys.readouterr().err
    assert not (tmp_path / "c.pt").exists()
