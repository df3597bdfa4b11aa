import torch

from rdn_kornia.models import RDN, fold_batch_norm, optimize_for_inference


def trained_like(rdn: RDN) -> RDN:
    """Non-trivial BatchNorm statistics and affine parameters, as after training."""
    for module in rdn.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            if module.affine:
                module.weight.data.uniform_(0.5, 1.5)
                module.bias.data.uniform_(-0.2, 0.2)
    return rdn.eval()


def test_folded_network_gives_the_same_descriptors():
    rdn = trained_like(RDN(mchan=1))
    image = torch.rand(2, 3, 45, 61)
    points = torch.rand(2, 30, 2) * torch.tensor([60.0, 44.0])
    with torch.no_grad():
        dense, sparse = rdn(image), rdn.at_points(image, points)
        optimized = optimize_for_inference(rdn)
        assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in optimized.modules())
        assert any(isinstance(m, torch.nn.BatchNorm2d) for m in rdn.modules())  # the original is untouched
        assert torch.allclose(optimized(image), dense, atol=1e-5)
        assert torch.allclose(optimized.at_points(image, points), sparse, atol=1e-5)


def test_fold_batch_norm_changes_the_output_if_statistics_are_ignored():
    rdn = trained_like(RDN(mchan=1))
    image = torch.rand(1, 3, 20, 20)
    with torch.no_grad():
        reference = rdn(image)
        for module in rdn.modules():  # folding must use these statistics, not the defaults
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.zero_()
                module.running_var.fill_(1.0)
        folded = fold_batch_norm(rdn)(image)
    assert not torch.allclose(folded, reference, atol=1e-3)


def test_compiled_network_gives_the_same_descriptors():
    rdn = trained_like(RDN(mchan=1))
    image = torch.rand(1, 3, 40, 52)
    points = torch.rand(1, 25, 2) * torch.tensor([51.0, 39.0])
    compiled = optimize_for_inference(rdn, compile=True)
    with torch.inference_mode():
        reference = rdn.at_points(image, points)
        assert torch.allclose(compiled.at_points(image, points), reference, atol=1e-5)
        assert torch.allclose(
            compiled.at_points(image.flip(-1), points), rdn.at_points(image.flip(-1), points), atol=1e-5
        )
    assert compiled.state_dict().keys() == optimize_for_inference(rdn).state_dict().keys()  # saves as the eager one
