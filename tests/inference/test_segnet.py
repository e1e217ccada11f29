"""The spectral segmentation U-Net: shapes, ONNX parity, and that it can learn."""

from __future__ import annotations

import io
import warnings

import numpy as np
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F

from inference.nets.segnet import N_CLASSES, PROFILES, SegNet, SegNetConfig, SpectralUNet


@pytest.fixture(autouse=True)
def one_torch_thread():
    """These tensors are tiny: on 2 shared cores torch's thread pool only adds waits (a 30-step
    training loop took 40 s with 2 threads under load, 3 s with 1)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def nets() -> dict[str, SegNet]:
    """One net per profile (the paper's has 31 M parameters: build it once)."""
    torch.manual_seed(0)
    return {name: SegNet(name).eval() for name in PROFILES}


@pytest.mark.parametrize(("profile", "size"), [("paper", 32), ("realtime", 256), ("realtime", 64)])
def test_output_matches_input_resolution(nets, profile: str, size: int) -> None:
    net = nets[profile]
    rgb = torch.rand(2, 3, size, size)
    with torch.no_grad():
        logits = net(rgb)
    assert logits.shape == (2, N_CLASSES, size, size)
    probs, labels = net.predict(rgb)
    assert probs.shape == (2, N_CLASSES, size, size) and labels.shape == (2, size, size)
    torch.testing.assert_close(probs.sum(dim=1), torch.ones(2, size, size))
    assert labels.dtype == torch.int64 and labels.min() >= 0 and labels.max() < N_CLASSES


def test_profiles_differ_in_size(nets) -> None:
    paper = sum(p.numel() for p in nets["paper"].parameters())
    realtime = sum(p.numel() for p in nets["realtime"].parameters())
    assert paper > 30e6 and realtime < 0.01 * paper
    assert PROFILES["paper"].dilation == 2 and PROFILES["realtime"].dilation == 2


def test_configurable_width_and_depth() -> None:
    config = SegNetConfig(base_channels=4, depth=2, upsample="bilinear", batch_norm=False)
    unet = SpectralUNet(config)
    assert unet(torch.rand(1, 36, 12, 20)).shape == (1, N_CLASSES, 12, 20)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in unet.modules())
    convs = [
        m for m in unet.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size == (3, 3)
    ]
    assert convs and all(m.dilation == (2, 2) and m.padding == (2, 2) for m in convs)


def test_rejects_sizes_the_net_cannot_pool(nets) -> None:
    with pytest.raises(ValueError, match="multiples of 16"):
        nets["paper"](torch.rand(1, 3, 40, 32))
    with pytest.raises(ValueError, match="unknown profile"):
        SegNet("huge")
    with pytest.raises(ValueError, match="upsample"):
        SegNetConfig(upsample="nearest")


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_realtime_onnx_export_matches_torch() -> None:
    torch.manual_seed(1)
    net = SegNet("realtime")
    # non-trivial BatchNorm statistics, so that folding them at export is exercised
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.2, 0.2)
    net.eval()
    rgb = torch.rand(1, 3, 256, 256)
    rgb[:, :, :32] *= 0.05  # a dark band: masked by the front end
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            net, (rgb,), buffer, opset_version=17, dynamo=False,
            input_names=["rgb"], output_names=["logits"],
        )  # fmt: skip
    options = ort.SessionOptions()
    options.intra_op_num_threads = 2
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    session = ort.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])
    (logits,) = session.run(None, {"rgb": rgb.numpy()})
    with torch.no_grad():
        expected = net(rgb).numpy()
    assert logits.shape == (1, N_CLASSES, 256, 256)
    assert np.abs(logits - expected).max() < 1e-4


def two_region_image(size: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """A reddish left half labelled meniscus (2), a greenish right half cartilage (1)."""
    generator = torch.Generator().manual_seed(2)
    rgb = torch.empty(1, 3, size, size)
    rgb[0, :, :, : size // 2] = torch.tensor([0.75, 0.25, 0.2])[:, None, None]
    rgb[0, :, :, size // 2 :] = torch.tensor([0.3, 0.7, 0.3])[:, None, None]
    rgb = (rgb + 0.03 * torch.randn(rgb.shape, generator=generator)).clamp(0, 1)
    labels = torch.full((1, size, size), 1, dtype=torch.int64)
    labels[0, :, : size // 2] = 2
    return rgb, labels


def test_sgd_on_cross_entropy_learns_two_regions() -> None:
    torch.manual_seed(3)
    net = SegNet("realtime").train()
    rgb, labels = two_region_image()
    optimiser = torch.optim.SGD(net.parameters(), lr=0.05, momentum=0.9)
    losses = []
    for _ in range(30):
        optimiser.zero_grad()
        loss = F.cross_entropy(net(rgb), labels)
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses
    net.eval()
    _, predicted = net.predict(rgb)
    assert (predicted == labels).float().mean() > 0.9
