"""GPU check: AMP against float32, the fast MC sampler against naive passes, a
one-process NCCL group, and forward / T=20 timings at DTU sizes, for both backbones.

On CUDA (the default, ``--device cuda``):

* **amp** -- one training step of each backbone (train mode, seeded dropout masks, a
  squared loss to a fixed random depth map, backward) under ``torch.autocast`` float16 (the
  loss multiplied by :data:`FP16_LOSS_SCALE`, as GradScaler does) and bfloat16 where the
  GPU has it, against the same step in strict float32 (TF32 off). Depth errors and the
  gradients' relative error must lie within :data:`AMP_TOLERANCES`.
* **mc** -- :func:`umvs.models.mc_sample` (shared trunk, stacked head) against a plain
  loop of ``T`` full forward passes in MC mode with the same seeded masks, strict
  float32, within :data:`MC_TOLERANCE`.
* **distributed** -- a one-process NCCL group (file store, no network): ``all_reduce``
  of a float32 and a float16 tensor, a ``broadcast`` and a ``barrier``.
* **timings** at DTU sizes (640x512; MVSNet 192 planes, CasMVSNet 48/32/8): the
  training shape (3 views) forward + backward in float32 and AMP float16, the test shape
  (5 views) forward in float32 and AMP float16 and ``mc_sample`` with T=20 (float32 runs
  with torch's defaults here, cuDNN's TF32 included). Seconds are the fastest of
  ``--repeats`` warm runs; peak memory is ``torch.cuda.max_memory_allocated`` above what
  the model and inputs hold.

``--device cpu --small`` runs the same code on the CPU at tiny sizes (:data:`SMALL`, T=4
where the timings say T=20), with bfloat16 autocast and gloo in place of NCCL (what
``tests/test_gpu_check.py`` runs).

Prints one JSON line. Exit status 0 when every check passed, 1 when one failed, 2 when
the device is missing (one line on stderr, no traceback).

Usage::

    python bench/gpu_check.py                          # on a GPU machine, about a minute
    python bench/gpu_check.py --device cpu --small --threads 1
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from umvs.models import CasMVSNetConfig, MVSNetConfig, build_model, mc_sample  # noqa: E402
from umvs.models.dropout import mc_mode, seeded_dropout  # noqa: E402

BACKBONES = ("mvsnet", "casmvsnet")

#: DTU at MVSNet's training resolution: 3 views to train on, 5 to test with; MVSNet's
#: 192 planes (also the count of the hypotheses CasMVSNet is given: they set its base
#: interval), CasMVSNet's 48/32/8 per stage; ``check_samples``: T of the MC check;
#: ``timed_samples``: T of the timed ``mc_sample`` (the paper's pseudo labels: 20).
DTU = {
    "width": 640,
    "height": 512,
    "train_views": 3,
    "test_views": 5,
    "planes": 192,
    "cascade_planes": (48, 32, 8),
    "check_samples": 8,
    "timed_samples": 20,
}
#: The same shapes shrunk until the whole run takes seconds on one CPU thread. No stage
#: has 16 planes (2 at its 3D U-Net's bottom): there torch 2.13's CPU (oneDNN) bfloat16
#: conv3d weight gradient now and then returns values of 1e30 or NaN.
SMALL = {
    "width": 64,
    "height": 32,
    "train_views": 2,
    "test_views": 3,
    "planes": 32,
    "cascade_planes": (32, 24, 8),
    "check_samples": 4,
    "timed_samples": 4,
}

#: Tolerances of the AMP step against float32, per autocast dtype (float16 carries 11
#: significant bits, bfloat16 8). ``depth_mae`` / ``depth_max``: mean and largest
#: |depth_amp - depth_fp32| over every pixel of every stage, in units of the depth range.
#: ``grad_rel``: |g_amp - g_fp32| / |g_fp32| over all parameter gradients together. The
#: gradient bound is loose on purpose: at random initialisation the probability volume is
#: nearly uniform, the logits differ across planes by little against their common offset,
#: and the gradient into the cost volume sums to zero over the planes, so rounding the
#: logits costs far more relative gradient than relative depth (CPU autocast, 32x32 to
#: 160x128: float16 0.14-0.18, bfloat16 0.40-0.69, at depth errors of 2e-4 and 2e-3). It
#: catches what breaks AMP: overflow, NaN, a kernel returning garbage.
AMP_TOLERANCES = {
    "float16": {"depth_mae": 2e-3, "depth_max": 1e-2, "grad_rel": 0.35},
    "bfloat16": {"depth_mae": 1e-2, "depth_max": 5e-2, "grad_rel": 0.8},
}

#: Largest |fast - naive| of the MC depth samples, mean, epistemic and aleatoric
#: variance, in units of the depth range (resp. its square): the two differ only in how
#: float32 sums are grouped (stacked batches pick other kernels).
MC_TOLERANCE = 1e-5

#: float16 backward runs on a loss multiplied by this (GradScaler's role, fixed here so
#: that both runs see one scale); gradients are divided by it before they are compared.
FP16_LOSS_SCALE = 2.0**10

#: The scene of every case (:func:`_plane_scene`): DTU's depth range in mm (425 to 425 +
#: 192 x 2.5) and the distance between neighbouring cameras.
SCENE_NEAR, SCENE_FAR, SCENE_BASELINE = 425.0, 905.0, 40.0


def main(argv=None) -> int:
    args = _parse(argv)
    try:
        device = _device(args.device)
    except DeviceMissing as err:
        print(f"gpu_check: error: {err}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    sizes = SMALL if args.small else DTU
    started = time.perf_counter()
    report = {"bench": "gpu_check", **_environment(device), "small": args.small, "sizes": sizes}
    sections: dict[str, float] = {}
    checks = {
        "amp": _section(sections, "amp", lambda: {name: _amp_check(name, device, sizes) for name in BACKBONES}),
        "mc": _section(sections, "mc", lambda: {name: _mc_check(name, device, sizes) for name in BACKBONES}),
        "distributed": _section(sections, "distributed", lambda: _distributed_check(device)),
    }
    report["checks"] = checks
    report["timings"] = _section(sections, "timings", lambda: {name: _timings(name, device, sizes, args.repeats) for name in BACKBONES})
    report["section_s"] = sections
    report["passed"] = all(_passed(check) for check in _leaves(checks))
    report["wall_s"] = round(time.perf_counter() - started, 2)
    print(json.dumps(report))
    return 0 if report["passed"] else 1


# --------------------------------------------------------------------------- checks


def _amp_check(name: str, device: torch.device, sizes: dict) -> dict:
    """``{dtype: {depth_mae, depth_max, grad_rel, finite, tolerance, passed}}`` of one
    training step under autocast against strict float32."""
    model, inputs, depth_range = _case(name, device, sizes, sizes["train_views"])
    model.train()
    targets = _random_targets(model, inputs)
    with _strict_float32():
        reference_depths, reference_grads = _train_step(model, inputs, targets, depth_range, None)
    results = {}
    for dtype in _amp_dtypes(device):
        depths, grads = _train_step(model, inputs, targets, depth_range, dtype)
        errors = [(amp - ref).abs() / depth_range for amp, ref in zip(depths, reference_depths)]
        tolerance = AMP_TOLERANCES[str(dtype).removeprefix("torch.")]
        result = {
            "depth_mae": _float(torch.cat([e.flatten() for e in errors]).mean()),
            "depth_max": _float(max(e.max() for e in errors)),
            "grad_rel": _float(
                torch.linalg.vector_norm((grads - reference_grads).double()) / torch.linalg.vector_norm(reference_grads.double())
            ),
            "finite": bool(torch.isfinite(grads).all() and all(torch.isfinite(d).all() for d in depths)),
            "tolerance": tolerance,
        }
        result["passed"] = result["finite"] and all(result[key] <= limit for key, limit in tolerance.items())
        results[str(dtype).removeprefix("torch.")] = result
    return results


def _mc_check(name: str, device: torch.device, sizes: dict) -> dict:
    """``mc_sample`` against ``T`` full forwards in MC mode with the same masks."""
    model, inputs, depth_range = _case(name, device, sizes, sizes["test_views"])
    _calibrate_batchnorm(model, inputs)
    samples, seed = sizes["check_samples"], 7
    with _strict_float32():
        fast = mc_sample(model, *inputs, T=samples, seed=seed, return_samples=True)
        depths, variances = _naive_samples(model, inputs, samples, seed)
    mean = depths.mean(dim=0)
    differences = {
        "samples": (fast.samples - depths).abs().max() / depth_range,
        "mean": (fast.mean - mean).abs().max() / depth_range,
        "epistemic_var": (fast.epistemic_var - ((depths - mean) ** 2).mean(dim=0)).abs().max() / depth_range**2,
        "aleatoric_var": (fast.aleatoric_var - variances.mean(dim=0)).abs().max() / depth_range**2,
    }
    result = {f"max_diff_{key}": _float(value) for key, value in differences.items()}
    result["T"] = samples
    result["samples_differ"] = bool(depths.std(dim=0).max() > 0)  # dropout did act
    result["tolerance"] = MC_TOLERANCE
    result["passed"] = result["samples_differ"] and all(float(v) <= MC_TOLERANCE for v in differences.values())
    return result


def _distributed_check(device: torch.device) -> dict:
    """A one-process group (NCCL on CUDA, gloo on the CPU): ``all_reduce`` of a float32
    and an AMP-dtype tensor (a world of one sums to itself) and a ``broadcast``."""
    backend = "nccl" if device.type == "cuda" else "gloo"
    result: dict = {"backend": backend}
    with tempfile.TemporaryDirectory() as folder:
        dist.init_process_group(backend, init_method=f"file://{folder}/store", rank=0, world_size=1)
        try:
            for dtype in (torch.float32, _amp_dtypes(device)[0]):
                values = torch.arange(1024, device=device).to(dtype)
                reduced = values.clone()
                dist.all_reduce(reduced, op=dist.ReduceOp.SUM)
                result[f"all_reduce_{str(dtype).removeprefix('torch.')}"] = bool(torch.equal(reduced, values))
            sent = torch.arange(16, device=device)
            received = sent.clone()
            dist.broadcast(received, src=0)
            result["broadcast"] = bool(torch.equal(received, sent))
            dist.barrier()
        finally:
            dist.destroy_process_group()
    result["passed"] = all(value for key, value in result.items() if key != "backend")
    return result


# --------------------------------------------------------------------------- timings


def _timings(name: str, device: torch.device, sizes: dict, repeats: int) -> dict:
    """Seconds (fastest warm run) and peak MiB of the training and test shapes."""
    amp = torch.float16 if device.type == "cuda" else torch.bfloat16
    result = {"amp_dtype": str(amp).removeprefix("torch."), **_train_timings(name, device, sizes, repeats, amp)}
    result.update(_test_timings(name, device, sizes, repeats, amp))
    result["mc_ratio_to_forward"] = round(result[f"mc_T{sizes['timed_samples']}"]["s"] / result["forward_fp32"]["s"], 2)
    return result


def _train_timings(name: str, device: torch.device, sizes: dict, repeats: int, amp: torch.dtype) -> dict:
    """Forward + backward at the training shape, float32 and under autocast ``amp``."""
    model, inputs, depth_range = _case(name, device, sizes, sizes["train_views"])
    model.train()
    targets = _random_targets(model, inputs)
    return {
        "train_step_fp32": _timed(device, repeats, lambda: _train_step(model, inputs, targets, depth_range, None)),
        "train_step_amp": _timed(device, repeats, lambda: _train_step(model, inputs, targets, depth_range, amp)),
    }


def _test_timings(name: str, device: torch.device, sizes: dict, repeats: int, amp: torch.dtype) -> dict:
    """Forward (float32, autocast ``amp``) and ``mc_sample`` at the test shape."""
    model, inputs, _ = _case(name, device, sizes, sizes["test_views"])
    samples = sizes["timed_samples"]
    return {
        "forward_fp32": _timed(device, repeats, lambda: _forward(model, inputs, None)),
        "forward_amp": _timed(device, repeats, lambda: _forward(model, inputs, amp)),
        f"mc_T{samples}": _timed(device, repeats, lambda: mc_sample(model, *inputs, T=samples, seed=0)),
    }


def _timed(device: torch.device, repeats: int, run) -> dict:
    """``{s, peak_mib}``: the fastest of ``repeats`` runs after one warm-up."""
    run()
    _sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    base = torch.cuda.memory_allocated(device) if device.type == "cuda" else 0
    seconds = []
    for _ in range(max(1, repeats)):
        _sync(device)
        start = time.perf_counter()
        run()
        _sync(device)
        seconds.append(time.perf_counter() - start)
    peak = (torch.cuda.max_memory_allocated(device) - base) / 2**20 if device.type == "cuda" else None
    return {"s": round(min(seconds), 4), "peak_mib": None if peak is None else round(peak, 1)}


# --------------------------------------------------------------------------- passes


def _case(name: str, device: torch.device, sizes: dict, views: int):
    """Seeded model (eval mode), ``[images, K, world_to_cam, depth_values]`` of
    :func:`_plane_scene`, and the depth range."""
    torch.manual_seed(0)
    if name == "mvsnet":
        config = MVSNetConfig(num_depths=sizes["planes"], validate_inputs=False)
    else:
        config = CasMVSNetConfig(ndepths=tuple(sizes["cascade_planes"]), validate_inputs=False)
    model = build_model(name, config).to(device).eval()
    inputs = [tensor.to(device) for tensor in _plane_scene(views, sizes["height"], sizes["width"], sizes["planes"])]
    return model, inputs, SCENE_FAR - SCENE_NEAR


def _plane_scene(views: int, height: int, width: int, planes: int) -> list[torch.Tensor]:
    """A textured fronto-parallel plane seen by cameras translated along x, so that the
    cost volume has a minimum (views of independent noise have none).

    Returns:
        ``images (1, V, 3, H, W)``, ``K (1, V, 3, 3)``, ``world_to_cam (1, V, 4, 4)`` and
        ``depth_values (1, planes)`` over ``[SCENE_NEAR, SCENE_FAR]``. The plane's depth
        is the one nearest the range's middle at which every view's disparity is a whole
        number of pixels; each source image is the reference one shifted by it.
    """
    generator = torch.Generator().manual_seed(1)
    texture = F.interpolate(torch.rand(1, 3, height // 4, width // 4, generator=generator), size=(height, width), mode="bilinear")
    focal = 1.2 * width
    K = torch.tensor([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]]).expand(1, views, 3, 3).clone()
    world_to_cam = torch.eye(4).expand(1, views, 4, 4).clone()
    disparity = round(focal * SCENE_BASELINE / ((SCENE_NEAR + SCENE_FAR) / 2))  # pixels per baseline at the plane
    images = [texture]
    for view in range(1, views):
        offset = (-1) ** view * ((view + 1) // 2)  # baselines: -1, +1, -2, +2, ...
        world_to_cam[:, view, 0, 3] = SCENE_BASELINE * offset  # u_src = u_ref + focal * t_x / depth
        images.append(torch.roll(texture, shifts=disparity * offset, dims=-1))
    depth_values = torch.linspace(SCENE_NEAR, SCENE_FAR, planes)[None]
    return [torch.stack(images, dim=1), K, world_to_cam, depth_values]


def _calibrate_batchnorm(model, inputs) -> None:
    """Set every BatchNorm's running statistics to those of one train-mode pass over
    ``inputs`` (the defaults, mean 0 and variance 1, saturate an untrained network's
    softmax in eval mode, and then every MC sample is the same one-hot depth)."""
    norms = [module for module in model.modules() if isinstance(module, torch.nn.modules.batchnorm._BatchNorm)]
    momenta = [norm.momentum for norm in norms]
    for norm in norms:
        norm.reset_running_stats()
        norm.momentum = None  # a cumulative average: after one pass, that pass's statistics
    model.train()
    with torch.no_grad(), seeded_dropout(model.backbone, 0, [0], inputs[0].shape[0]):
        model(*inputs)
    model.eval()
    for norm, momentum in zip(norms, momenta):
        norm.momentum = momentum


def _train_step(model, inputs, targets: list[torch.Tensor], depth_range: float, dtype) -> tuple[list[torch.Tensor], torch.Tensor]:
    """One forward + backward of ``model`` (in train mode) under autocast ``dtype``
    (``None``: float32) with the dropout masks of sample 0 and a squared loss to ``targets``
    (smooth, so a small depth error makes a small gradient error).

    Returns:
        The float32 depth maps of every stage, and every parameter's gradient in one
        float32 vector (zeros for a parameter the step does not reach).
    """
    model.zero_grad(set_to_none=True)
    scale = FP16_LOSS_SCALE if dtype == torch.float16 else 1.0
    with seeded_dropout(model.backbone, 0, [0], inputs[0].shape[0]), _autocast(inputs[0].device, dtype):
        depths = _stage_depths(model(*inputs))
        loss = sum((((depth.float() - target) / depth_range) ** 2).mean() for depth, target in zip(depths, targets))
    (loss * scale).backward()
    grads = torch.cat([_grad(parameter) / scale for parameter in model.parameters()])
    return [depth.detach().float() for depth in depths], grads


def _random_targets(model, inputs) -> list[torch.Tensor]:
    """A fixed random depth map per depth output of ``model``, uniform over the
    hypotheses' range."""
    with torch.no_grad(), seeded_dropout(model.backbone, 0, [0], inputs[0].shape[0]):
        shapes = [depth.shape for depth in _stage_depths(model(*inputs))]
    generator = torch.Generator().manual_seed(3)
    low, high = float(inputs[3][0, 0]), float(inputs[3][0, -1])
    return [(low + (high - low) * torch.rand(shape, generator=generator)).to(inputs[0].device) for shape in shapes]


def _naive_samples(model, inputs, samples: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(T, B, h, w)`` depths and aleatoric variances of ``T`` full forwards, sample
    ``t`` with the masks :func:`mc_sample` gives sample ``t``."""
    batch = inputs[0].shape[0]
    depths, variances = [], []
    with torch.no_grad(), mc_mode(model):
        for sample in range(samples):
            with seeded_dropout(model.backbone, seed, [sample], batch):
                out = model(*inputs)
            depths.append(out["depth"])
            variances.append(torch.exp(out["log_var"]))
    return torch.stack(depths), torch.stack(variances)


def _forward(model, inputs, dtype):
    with torch.no_grad(), _autocast(inputs[0].device, dtype):
        return model(*inputs)


def _autocast(device: torch.device, dtype):
    """``torch.autocast`` to ``dtype``; ``None``: off (float32)."""
    return torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None)


def _stage_depths(out: dict) -> list[torch.Tensor]:
    """Every depth map of a forward: CasMVSNet's ``stage1..3``, else MVSNet's one."""
    stages = sorted(key for key in out if key.startswith("stage"))
    return [out[key]["depth"] for key in stages] if stages else [out["depth"]]


def _grad(parameter: torch.Tensor) -> torch.Tensor:
    grad = parameter.grad
    return torch.zeros(parameter.numel(), device=parameter.device) if grad is None else grad.detach().float().flatten()


@contextlib.contextmanager
def _strict_float32():
    """float32 matmuls and convolutions without TF32 (cuDNN's default allows it)."""
    previous = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = previous


# --------------------------------------------------------------------------- helpers


class DeviceMissing(Exception):
    """The requested device is not there."""


def _device(name: str) -> torch.device:
    device = torch.device(name)
    if device.type == "cpu":
        return device
    if device.type != "cuda":
        raise DeviceMissing(f"--device {name}: expected cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise DeviceMissing(f"--device {name}: no CUDA device here (torch {torch.__version__}, {build}); run with --device cpu --small")
    index = 0 if device.index is None else device.index
    if index >= torch.cuda.device_count():
        raise DeviceMissing(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) here")
    torch.cuda.set_device(index)
    return torch.device("cuda", index)


def _environment(device: torch.device) -> dict:
    info = {"device": "cpu", "torch": torch.__version__, "cuda": torch.version.cuda, "threads": torch.get_num_threads()}
    if device.type == "cuda":
        info.update(
            device=torch.cuda.get_device_name(device),
            capability=".".join(map(str, torch.cuda.get_device_capability(device))),
            cudnn=torch.backends.cudnn.version(),
        )
    return info


def _amp_dtypes(device: torch.device) -> list[torch.dtype]:
    """float16 and bfloat16 on a GPU that has bfloat16 (Ampere on), float16 on Turing
    (the paper's 2080Ti); bfloat16 on the CPU."""
    if device.type != "cuda":
        return [torch.bfloat16]
    return [torch.float16, torch.bfloat16] if torch.cuda.is_bf16_supported(including_emulation=False) else [torch.float16]


def _section(seconds: dict, name: str, run):
    """``run()``, its wall time recorded as ``seconds[name]``."""
    start = time.perf_counter()
    result = run()
    seconds[name] = round(time.perf_counter() - start, 2)
    return result


def _leaves(checks: dict):
    """Every dict of ``checks`` that carries a ``passed``."""
    if "passed" in checks:
        yield checks
        return
    for value in checks.values():
        if isinstance(value, dict):
            yield from _leaves(value)


def _passed(check: dict) -> bool:
    return bool(check["passed"])


def _float(value) -> float:
    return float(f"{float(value):.3g}")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _parse(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda", help="cuda, cuda:N or cpu (cpu: bfloat16 autocast, gloo)")
    parser.add_argument("--small", action="store_true", help=f"tiny sizes {SMALL} instead of DTU's {DTU}")
    parser.add_argument("--repeats", type=int, default=3, help="timed warm runs per case (the fastest is reported)")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads on the CPU (0: torch's default)")
    return parser.parse_args(argv)


if __name__ == "__main__":
    sys.exit(main())
