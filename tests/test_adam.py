"""FusedAdam (one Taichi pass) against its twin torch.optim.Adam."""

import pytest
import torch

from fastunc.kernels import FusedAdam


@pytest.mark.parametrize("wd", [0.0, 1e-2])
def test_fused_adam_matches_torch_adam(wd):
    g = torch.Generator().manual_seed(0)
    a = [torch.randn(1000, generator=g), torch.randn(7, 3, generator=g)]
    b = [x.clone() for x in a]
    pa = [torch.nn.Parameter(x) for x in a]
    pb = [torch.nn.Parameter(x) for x in b]
    kw = dict(lr=1e-2, betas=(0.9, 0.99), eps=1e-15, weight_decay=wd)
    oa, ob = FusedAdam(pa, **kw), torch.optim.Adam(pb, **kw)
    for step in range(20):
        grads = [torch.randn(x.shape, generator=g) * (step + 1) for x in pa]
        for p, q, gr in zip(pa, pb, grads):
            p.grad = gr.clone()
            q.grad = gr.clone()
        oa.step()
        ob.step()
    for p, q in zip(pa, pb):
        assert torch.allclose(p, q, rtol=1e-5, atol=1e-6)
    # state round-trips through state_dict like torch's
    oc = FusedAdam([torch.nn.Parameter(x.detach().clone()) for x in pa], **kw)
    oc.load_state_dict(oa.state_dict())
    assert torch.equal(oc.state_dict()["state"][0]["exp_avg"], oa.state_dict()["state"][0]["exp_avg"])


def test_fused_adam_rejects_bad_settings_and_params():
    with pytest.raises(ValueError):
        FusedAdam([torch.nn.Parameter(torch.zeros(3))], lr=-1.0)
    p = torch.nn.Parameter(torch.zeros(3, dtype=torch.float64))
    p.grad = torch.ones(3, dtype=torch.float64)
    with pytest.raises(ValueError, match="float32"):
        FusedAdam([p]).step()
