"""nets.common.Transformer: nn.TransformerEncoder's modules and outputs, its own faster forward pass."""

import torch
from torch import nn

from vmbrl3_sb3.nets.common import transformer


def test_same_outputs_gradients_and_state_dict_as_torchs_encoder():
    torch.manual_seed(0)
    fast = transformer(32, 4, 2)
    reference = nn.TransformerEncoder(fast.layers[0], num_layers=2, enable_nested_tensor=False)
    reference.load_state_dict(fast.state_dict())
    assert list(reference.state_dict()) == list(fast.state_dict())
    assert not torch.equal(fast.layers[0].linear1.weight, torch.zeros_like(fast.layers[0].linear1.weight))
    x = torch.randn(5, 16, 32, requires_grad=True)
    out, expected = fast(x), reference(x)
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)
    (grad,) = torch.autograd.grad(out.square().sum(), x)
    (expected_grad,) = torch.autograd.grad(expected.square().sum(), x)
    torch.testing.assert_close(grad, expected_grad, atol=1e-4, rtol=1e-4)
    with torch.no_grad():  # torch's fused inference path on one side
        torch.testing.assert_close(fast(x), reference.eval()(x), atol=1e-5, rtol=1e-5)
