import numpy as np
import pytest
import torch
from torch import nn

from wamival.detect.cnn import DetectionRefinementNet
from wamival.dnntest.model import Affine, MaxPoolOp, ModelWrapper, ReLUOp


def _ndr_random_bn(seed: int = 0) -> DetectionRefinementNet:
    torch.manual_seed(seed)
    net = DetectionRefinementNet()
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.1, 0.1)
    return net


def test_layers_of_ndr():
    w = ModelWrapper(DetectionRefinementNet(), input_shape=(4, 21, 21))
    assert [li.name for li in w.layers] == ["layers.0", "layers.3", "layers.7", "layers.11", "layers.14"]
    assert [li.shape for li in w.layers] == [(32, 21, 21), (32, 21, 21), (64, 10, 10), (128,), (2,)]
    assert [li.relu for li in w.layers] == [True, True, True, True, False]


def test_a_non_piecewise_linear_layer_is_named_by_the_lp_view():
    net = nn.Sequential(nn.Linear(2, 3), nn.Sequential(nn.Tanh()), nn.Linear(3, 1))
    w = ModelWrapper(net, input_shape=(2,))
    assert [li.name for li in w.layers] == ["0", "2"] and w.layers[0].relu
    with pytest.raises(ValueError, match=r"Tanh at '1\.0' is not one.*gradient and l0 engines"):
        w.affine_graph()


def test_a_residual_forward_is_traced():
    class Residual(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.a = nn.Linear(3, 3)
            self.b = nn.Linear(3, 3)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return torch.relu(self.b(x) + self.a(x))

    net = Residual().eval()
    w = ModelWrapper(net, input_shape=(3,))
    assert [li.name for li in w.layers] == ["b", "a", "add", "relu"]  # the output is the last layer
    assert w.feeders("add") == ["b", "a"]
    x = torch.rand(4, 3, generator=torch.Generator().manual_seed(0))
    acts = w.activations(x)
    torch.testing.assert_close(acts["add"], net.b(x) + net.a(x))


def test_softmax_inside_is_a_nonlinearity_the_lp_view_refuses():
    w = ModelWrapper(nn.Sequential(nn.Linear(2, 2), nn.Softmax(dim=1), nn.Linear(2, 2)), input_shape=(2,))
    with pytest.raises(ValueError, match="Softmax"):
        w.affine_graph()


def test_wrong_shape_and_range(tiny_cnn):
    w = ModelWrapper(tiny_cnn, input_shape=(1, 6, 6))
    with pytest.raises(ValueError, match=r"shape \(N, 1, 6, 6\)"):
        w.check_inputs(np.zeros((2, 1, 5, 6), np.float32))
    with pytest.raises(ValueError, match="input range"):
        w.check_inputs(np.full((2, 1, 6, 6), 1.5, np.float32))
    with pytest.raises(ValueError, match="input_shape"):
        ModelWrapper(tiny_cnn, input_shape=(2, 6, 6))


def test_mode_is_restored_and_eval_is_used():
    net = _ndr_random_bn()
    net.train()
    net.layers[1].eval()  # a mixed state must come back exactly
    w = ModelWrapper(net, input_shape=(4, 21, 21))
    before = [m.training for m in net.modules()]
    x = torch.rand(3, 4, 21, 21, generator=torch.Generator().manual_seed(1))
    acts = w.activations(x)
    w.gradient(x, lambda a: a["output"][:, 1])
    w.predict(x)
    assert [m.training for m in net.modules()] == before
    net.eval()
    torch.testing.assert_close(acts["layers.3"], net.layers[:5](x))
    net.train()
    net.layers[1].eval()
    with pytest.raises(RuntimeError), w.mode():
        assert not net.training
        raise RuntimeError("inside")
    assert [m.training for m in net.modules()] == before


def test_a_model_in_eval_mode_is_not_written_to(monkeypatch):
    """activations / gradient / predict on a model already in eval mode set no module attribute (the
    engines call them per forward pass); a model in train mode still runs in eval mode."""
    net = _ndr_random_bn().eval()
    w = ModelWrapper(net, input_shape=(4, 21, 21))
    writes = []
    real = torch.nn.Module.__setattr__
    monkeypatch.setattr(torch.nn.Module, "__setattr__",
                        lambda m, name, value: (writes.append(name), real(m, name, value))[1])
    x = torch.rand(2, 4, 21, 21, generator=torch.Generator().manual_seed(2))
    acts = w.activations(x)
    w.gradient(x, lambda a: a["output"][:, 1])
    w.predict(x)
    assert writes == []
    net.train()
    torch.testing.assert_close(w.activations(x)["layers.3"], acts["layers.3"])
    assert "training" in writes and net.training


def test_activations_and_gradient_match_torch_func():
    net = _ndr_random_bn(2).eval()
    w = ModelWrapper(net, input_shape=(4, 21, 21))
    x = torch.rand(2, 4, 21, 21, generator=torch.Generator().manual_seed(3))
    acts = w.activations(x)
    torch.testing.assert_close(acts["layers.11"], net.layers[:13](x))
    torch.testing.assert_close(acts["layers.14"], net(x))

    def unit(xx: torch.Tensor) -> torch.Tensor:
        return net.layers[:9](xx)[:, 5, 4, 6].sum()

    want = torch.func.grad(unit)(x)
    got = w.gradient(x, lambda a: a["layers.7"][:, 5, 4, 6])
    torch.testing.assert_close(got, want)


def _run_ops(ops: list, x: torch.Tensor) -> torch.Tensor:
    h = x.double()
    for op in ops:
        if isinstance(op, Affine):
            h = op(h)
        elif isinstance(op, ReLUOp):
            h = torch.relu(h)
        else:
            assert isinstance(op, MaxPoolOp)
            h = nn.functional.max_pool2d(h, op.kernel, op.stride, op.padding)
    return h


def test_batch_norm_folding_equals_eval_model():
    net = _ndr_random_bn(4)
    net.train()
    w = ModelWrapper(net, input_shape=(4, 21, 21))
    x = torch.rand(5, 4, 21, 21, generator=torch.Generator().manual_seed(5))
    got = _run_ops(w.affine_sequence(), x)
    want = net.eval()(x).double()
    assert torch.max(torch.abs(got - want)) < 1e-5


def test_sparse_conv_matrix_matches_conv(tiny_cnn):
    w = ModelWrapper(tiny_cnn, input_shape=(1, 6, 6))
    conv = w.affine_sequence()[0]
    mat, bias = conv.as_sparse()
    x = torch.rand(1, 1, 6, 6, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    np.testing.assert_allclose(mat @ x.numpy().reshape(-1) + bias, conv(x).numpy().reshape(-1), atol=1e-12)
