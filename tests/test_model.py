"""The model so far (settings III and IV): output keys and shapes (lite; the full preset is
in tests/test_unet3d.py, where its cost is), gradient
paths, bad input, setting IV's depth source, and a tiny seeded over-fit on one frame."""
import time

import pytest
import torch

from ocsop_lite.config import get_config
from ocsop_lite.losses import ssc_losses
from ocsop_lite.model.ocsop import build_model
from ocsop_lite.testing import fake_batch, procedural_frame


@pytest.fixture(scope="module")
def lite():
    return get_config("lite")


def test_setting_III_outputs(lite):
    torch.manual_seed(0)
    model = build_model(lite, "III")
    batch = fake_batch(lite, batch_size=2)
    out = model(batch, stage=1)
    g, (H, W) = lite.grid, lite.image.input_hw            # lite: output 128x128x16 from a 64x64x8 lifting grid
    assert out["ssc_logits"].shape == (2, 20, *g.dims)
    assert out["f3d"].shape == (2, lite.edd.feat_channels, *g.lift_dims)
    assert out["latent"].shape == (2, lite.unet.channels[-1], *g.latent_dims)
    assert [tuple(d.shape) for d in out["depth_logits"]] == [(2, lite.edd.depth_bins, -(-H // s), -(-W // s))
                                                             for s in lite.edd.lift_scales]
    assert "det" not in out and "latent_fused" not in out
    # F3D is zero outside the FoV of the lifting grid
    outside = ~batch["fov_mask"].view(2, 1, *g.lift_dims).expand_as(out["f3d"])
    assert (out["f3d"][outside] == 0).all() and (out["f3d"][~outside] != 0).any()
    # stage 2 runs no U-Net
    out2 = model(batch, stage=2)
    assert "ssc_logits" not in out2 and "latent" not in out2 and "f3d" in out2


def test_gradients_reach_encoder_through_both_decoders_from_the_ssc_loss(lite):
    torch.manual_seed(0)
    model = build_model(lite, "III")
    batch = fake_batch(lite)
    terms = ssc_losses(model(batch, stage=1), batch, lite, use_depth=False)    # SSC terms only
    sum(terms.values()).backward()
    edd = model.edd
    for part in (edd.depth_decoder, edd.content_decoder, edd.encoder):
        g = sum(p.grad.abs().sum().item() for p in part.parameters() if p.grad is not None)
        assert g > 0, part.__class__.__name__


def test_setting_IV_outputs_and_depth_source(lite):
    torch.manual_seed(0)
    model = build_model(lite, "IV").eval()
    assert model.edd is None
    batch = fake_batch(lite)
    frame = procedural_frame(lite)
    batch = {**batch, "depth": frame["depth"]}
    with torch.no_grad():
        out = model(batch, stage=1)
        assert out["ssc_logits"].shape == (1, 20, *lite.grid.dims) and "depth_logits" not in out
        again = model(batch, stage=1)                         # the noise is seeded per frame
        assert torch.equal(out["ssc_logits"], again["ssc_logits"])
        other = dict(batch, meta=[dict(batch["meta"][0], frame="000001")])
        assert not torch.equal(model(other, stage=1)["f3d"], out["f3d"])
        ext = model({**batch, "ext_depth": frame["depth"]}, stage=1)   # an external depth map wins
        assert not torch.equal(ext["f3d"], out["f3d"])
    assert ssc_losses(out, batch, lite).keys() == {"ce", "sem_scal", "geo_scal"}   # no EDD, no depth term


def test_settings_with_object_branch_need_it(lite):
    from ocsop_lite.model.fusion import BoxFusion, ConcatBoxFusion

    assert isinstance(build_model(lite, "I").fusion, BoxFusion)          # built from the config
    assert isinstance(build_model(lite, "II").fusion, ConcatBoxFusion)
    assert build_model(lite, "III").detector is None and build_model(lite, "IV").fusion is None
    det = build_model(lite, "I").detector
    with pytest.raises(ValueError, match="both detector= and fusion="):
        build_model(lite, "I", detector=det)
    with pytest.raises(ValueError, match="no detection branch"):
        build_model(lite, "III", detector=det)
    with pytest.raises(ValueError, match="setting"):
        build_model(lite, "V")


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("key,value,match", [
    ("img", torch.zeros(1, 3, 90, 305), r"batch\['img'\]: expected \(B, 3, 92, 305\)"),
    ("img", torch.zeros(3, 92, 305), r"batch\['img'\]"),
    ("proj_uv", torch.zeros(1, 100, 2), r"batch\['proj_uv'\]: expected shape \(1, 32768, 2\)"),
    ("proj_depth", torch.zeros(1, 32768, 1), r"batch\['proj_depth'\]: expected shape \(1, 32768\)"),
    ("fov_mask", torch.ones(1, 32768), r"batch\['fov_mask'\]: expected dtype torch.bool"),
])
def test_bad_shapes_raise_naming_the_tensor(lite, key, value, match):
    model = build_model(lite, "III")
    batch = fake_batch(lite)
    batch[key] = value
    with pytest.raises(ValueError, match=match):
        model(batch)


@pytest.mark.parametrize("key", ["img", "proj_uv", "proj_depth"])
def test_nan_input_raises(lite, key):
    model = build_model(lite, "III")
    batch = fake_batch(lite)
    batch[key] = batch[key].clone()
    batch[key].view(-1)[3] = float("nan")
    with pytest.raises(ValueError, match=rf"batch\['{key}'\] contains NaN"):
        model(batch)


def test_missing_key_and_bad_stage(lite):
    model = build_model(lite, "III")
    batch = fake_batch(lite)
    with pytest.raises(ValueError, match="stage"):
        model(batch, stage=4)
    del batch["proj_uv"]
    with pytest.raises(ValueError, match=r"batch\['proj_uv'\] is missing"):
        model(batch)
    iv = build_model(lite, "IV")
    b = fake_batch(lite)
    b["depth"] = b["depth"][:, :, :-1]
    with pytest.raises(ValueError, match=r"batch\['depth'\]: expected shape \(1, 92, 305\)"):
        iv(b)


def test_batch_without_depth_raises_in_the_loss(lite):
    model = build_model(lite, "III")
    batch = fake_batch(lite, with_depth=False)
    out = model(batch, stage=1)
    with pytest.raises(ValueError, match="has_depth"):
        ssc_losses(out, batch, lite)


# --------------------------------------------------------------------------- over-fit
def _miou_in_fov(pred, target, fov):
    ious = []
    for c in target[fov].unique().tolist():
        p, g = (pred == c) & fov, (target == c) & fov
        ious.append(((p & g).sum() / (p | g).sum()).item())
    return sum(ious) / len(ious)


def test_overfit_one_procedural_frame(lite):
    """A seeded over-fit on one frame (25 steps, AdamW lr 1e-2, all four loss terms): the
    loss falls by 2.5x and the training-frame mIoU (FoV, the 5 classes present, predicted
    with the batch statistics of that frame, i.e. BatchNorm in train mode) ends well above
    chance (~0.05 for a uniform guess over 20 classes). ~8 s on one idle core."""
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        batch = procedural_frame(lite)
        model = build_model(lite, "III")
        opt = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.0)
        t0, losses = time.perf_counter(), []
        for _ in range(25):
            out = model(batch, stage=1)
            loss = sum(ssc_losses(out, batch, lite).values())
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        with torch.no_grad():
            pred = model(batch, stage=1)["ssc_logits"].argmax(1)
        miou = _miou_in_fov(pred, batch["target"], batch["fov_mask_out"])
        assert losses[-1] < losses[0] / 2.5, losses
        assert miou > 0.5, miou
        print(f"over-fit: loss {losses[0]:.2f} -> {losses[-1]:.2f}, FoV mIoU {miou:.3f}, {time.perf_counter() - t0:.1f} s")
    finally:
        torch.set_num_threads(threads)


# --------------------------------------------------------------------------- seed rule (issue 11)
def _sd(model, prefix):
    return {k: v for k, v in model.state_dict().items() if k.startswith(prefix)}


def _same(a, b):
    return a.keys() == b.keys() and len(a) > 0 and all(torch.equal(a[k], b[k]) for k in a)


def test_seed_rule_shared_modules_identical_across_settings(lite):
    models = {s: build_model(lite, s, seed=7) for s in ("I", "II", "III", "IV")}
    for s in ("I", "II"):
        assert _same(_sd(models["III"], "edd."), _sd(models[s], "edd.")), s
        assert _same(_sd(models["III"], "unet."), _sd(models[s], "unet.")), s
    assert _same(_sd(models["III"], "unet."), _sd(models["IV"], "unet."))          # IV shares the U-Net
    assert _same(_sd(models["I"], "detector."), _sd(models["II"], "detector."))
    # the two fusions' common parts (box MLP, fusion convolutions) start identical too
    for part in ("fusion.tokenizer.", "fusion.fuse."):
        assert _same(_sd(models["I"], part), _sd(models["II"], part)), part
    # default seed = cfg.train.seed
    assert _same(build_model(lite, "I").state_dict(), build_model(lite, "I", seed=lite.train.seed).state_dict())


def test_seed_rule_different_seeds_differ_and_global_rng_untouched(lite):
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a, b = build_model(lite, "I", seed=0), build_model(lite, "I", seed=1)
    assert torch.equal(torch.get_rng_state(), before)                               # build_model leaves it alone
    for prefix in ("edd.", "unet.", "detector.", "fusion.tokenizer."):
        sa, sb = _sd(a, prefix), _sd(b, prefix)
        weights = [k for k in sa if k.endswith("weight") and sa[k].numel() > 1 and sa[k].std() > 0]
        assert weights and all(not torch.equal(sa[k], sb[k]) for k in weights), prefix
    # the same seed again: byte-identical, whatever was built before
    assert _same(build_model(lite, "I", seed=1).state_dict(), b.state_dict())


# --------------------------------------------------------------------------- fusion modes (issue 11)
class _IdentityFusion(torch.nn.Module):
    def forward(self, latent, boxes, box_feats):
        return latent


def _boxes_batch(cfg):
    batch = fake_batch(cfg)
    batch["boxes"] = [torch.tensor([[15.0, 2.0, -1.0, 4.2, 1.8, 1.6, 0.3], [25.0, -4.0, -1.0, 4.0, 1.7, 1.5, -1.2],
                                    [9.0, 5.0, -1.2, 0.8, 0.6, 1.7, 0.0]])]
    batch["box_labels"] = [torch.tensor([0, 0, 1])]
    return batch


def _fusion_model(cfg):
    import dataclasses

    c = dataclasses.replace(cfg, det=dataclasses.replace(cfg.det, obj_threshold=0.0))   # every candidate passes
    model = build_model(c, "I", seed=0).eval()
    with torch.no_grad():                       # the last fusion conv is zero-initialised: make it act
        torch.nn.init.normal_(model.fusion.fuse[-1].weight, std=0.5)
    return model


def test_fusion_bypass_equals_identity_fusion_and_differs_from_fusion_on(lite):
    import copy

    model = _fusion_model(lite)
    batch = _boxes_batch(lite)
    with torch.no_grad():
        off = model(batch, stage=3, fusion_mode="off")
        ident = copy.deepcopy(model)
        ident.fusion = _IdentityFusion()
        ref = ident(batch, stage=3)
        on = model(batch, stage=3)
        model.fusion_mode = "off"                 # the attribute does the same as the keyword
        off_attr = model(batch, stage=3)
        model.fusion_mode = "pred"
    assert "det" in off and len(off["boxes"][0]) > 0          # everything else still ran
    assert "fused_boxes" not in off and torch.equal(off["latent_fused"], off["latent"])
    assert torch.equal(off["ssc_logits"], ref["ssc_logits"])
    assert torch.equal(off_attr["ssc_logits"], off["ssc_logits"])
    assert not torch.equal(on["ssc_logits"], off["ssc_logits"])
    with pytest.raises(ValueError, match="fusion_mode"):
        model(batch, stage=3, fusion_mode="none")


def test_fusion_with_ground_truth_boxes(lite):
    model = _fusion_model(lite)
    batch = _boxes_batch(lite)
    with torch.no_grad():
        gt = model(batch, stage=3, fusion_mode="gt")
        bx = batch["boxes"][0]
        onehot = torch.zeros(3, 3)
        onehot[torch.arange(3), batch["box_labels"][0]] = 1.0
        vec = torch.cat([bx[:, :6], torch.sin(bx[:, 6:]), torch.cos(bx[:, 6:]), onehot, torch.ones(3, 1)], 1)
        feat_in = gt.get("fusion_in", gt["latent"])                           # the U-Net level the fusion writes
        feat_out = gt.get("fusion_out", gt["latent_fused"])
        fused = model.fusion(feat_in, [bx], [vec])                             # by hand
    assert torch.equal(gt["fused_boxes"][0], bx)
    assert torch.equal(feat_out, fused)
    assert not torch.equal(feat_out, feat_in)
    no_boxes = fake_batch(lite)
    del no_boxes["boxes"], no_boxes["box_labels"]
    with pytest.raises(ValueError, match="fusion_mode 'gt' needs batch"):
        model(no_boxes, stage=3, fusion_mode="gt")


def test_stage3_training_mixes_jittered_ground_truth_boxes(lite):
    import dataclasses

    batch = _boxes_batch(lite)
    n_gt = batch["boxes"][0].shape[0]

    def fused_and_predicted(prob, jitter, train=True):
        c = dataclasses.replace(lite, fusion=dataclasses.replace(lite.fusion, gt_mix_prob=prob, gt_jitter=jitter))
        model = build_model(c, "I", seed=0)
        model.train(train)
        model.detector.eval()
        torch.manual_seed(0)
        out = model(batch, stage=3)
        return out["fused_boxes"][0], out["boxes"][0]

    fused, pred = fused_and_predicted(1.0, (0.0, 0.0, 0.0, 0.0))
    assert torch.equal(fused[:len(pred)], pred) and torch.equal(fused[len(pred):], batch["boxes"][0])
    fused, pred = fused_and_predicted(0.0, (0.5, 0.2, 0.1, 0.2))
    assert torch.equal(fused, pred)
    fused, pred = fused_and_predicted(1.0, (0.5, 0.2, 0.1, 0.2), train=False)   # evaluation never mixes
    assert torch.equal(fused, pred)
    fused, pred = fused_and_predicted(1.0, (0.5, 0.2, 0.1, 0.2))
    d = fused[len(pred):] - batch["boxes"][0]
    assert fused.shape[0] == len(pred) + n_gt and not torch.equal(d, torch.zeros_like(d))
    assert d[:, :2].abs().max() < 5 * 0.5 and d[:, 2].abs().max() < 5 * 0.2 and d[:, 6].abs().max() < 5 * 0.2
    ratio = fused[len(pred):, 3:6] / batch["boxes"][0][:, 3:6]
    assert torch.allclose(ratio, ratio[:, :1].expand_as(ratio))            # one scale per box: shape kept


def test_ground_truth_jitter_has_the_stated_statistics(lite):
    """Over 6000 ground-truth boxes: each joins with probability gt_mix_prob; centre x / y / z and
    yaw move by zero-mean Gaussians of the configured sigmas; the size is scaled by one log-normal
    factor per box, exp(s * mean of three standard normals), a log-size std of s / sqrt(3); the
    objectness is uniform in (obj_threshold, 1)."""
    import dataclasses

    sxy, sz, ssize, syaw = 0.5, 0.2, 0.1, 0.2
    c = dataclasses.replace(lite, fusion=dataclasses.replace(lite.fusion, gt_mix_prob=1.0,
                                                              gt_jitter=(sxy, sz, ssize, syaw)))
    model = build_model(c, "I", seed=0)
    n = 6000
    gen = torch.Generator().manual_seed(1)
    gt = torch.cat([torch.rand(n, 3, generator=gen) * torch.tensor([40.0, 40.0, 2.0]) + torch.tensor([5.0, -20.0, -2.0]),
                    torch.rand(n, 3, generator=gen) * 3 + 0.5, torch.rand(n, 1, generator=gen) * 6 - 3], 1)
    batch = {"img": torch.zeros(1, 3, 4, 4), "boxes": [gt], "box_labels": [torch.randint(0, 3, (n,), generator=gen)]}
    torch.manual_seed(0)
    boxes, vectors = model.mix_gt_boxes(batch, [torch.zeros(0, 7)], [torch.zeros(0, 8 + 3 + 1)])
    d = boxes[0] - gt
    logs = torch.log(boxes[0][:, 3:6] / gt[:, 3:6])
    assert torch.allclose(logs, logs[:, :1].expand_as(logs), atol=1e-5)          # one scale per box
    want = {"x": (d[:, 0], sxy), "y": (d[:, 1], sxy), "z": (d[:, 2], sz), "log size": (logs[:, 0], ssize / 3 ** 0.5),
            "yaw": (d[:, 6], syaw)}
    for name, (x, sigma) in want.items():
        # sample std of 6000 normals: relative error ~ 1 / sqrt(2 n) = 0.9 %; mean: sigma / sqrt(n) = 1.3 % of sigma
        assert abs(float(x.std()) / sigma - 1) < 0.05, (name, float(x.std()), sigma)
        assert abs(float(x.mean())) < 0.05 * sigma, (name, float(x.mean()))
    o = vectors[0][:, -1]
    thr = c.det.obj_threshold
    assert float(o.min()) > thr and float(o.max()) < 1 and abs(float(o.mean()) - (1 + thr) / 2) < 0.02
    half = dataclasses.replace(c, fusion=dataclasses.replace(c.fusion, gt_mix_prob=0.5))
    torch.manual_seed(0)
    boxes, _ = build_model(half, "I", seed=0).mix_gt_boxes(batch, [torch.zeros(0, 7)], [torch.zeros(0, 12)])
    assert abs(boxes[0].shape[0] / n - 0.5) < 0.03                               # per box, not per frame


# --------------------------------------------------------------------------- setting IV's depth model (issue 11)
def _noisy(depth, seeds, cfg, **kw):
    from ocsop_lite.model.lifting import noisy_depth

    u = cfg.unet
    args = dict(sigma=u.pl_noise, sigma_per_m=u.pl_noise_per_m, corr=u.pl_corr, frame_share=u.pl_frame_share,
                blur=u.pl_blur)
    args.update(kw)
    return noisy_depth(depth, seeds=seeds, **args)


def test_iv_depth_error_follows_its_stated_curve(lite):
    """On planes of constant depth (no boundary) the AbsRel over 100 frames is the stated
    e^(s^2/2) (2 Phi(s) - 1), s = pl_noise + pl_noise_per_m d, within 10 %, and it grows with distance."""
    from ocsop_lite.model.lifting import noisy_depth_absrel

    H, W = lite.image.input_hw
    measured = {}
    for d in (5.0, 20.0, 45.0):
        depth = torch.full((100, H, W), d)
        est = _noisy(depth, list(range(100)), lite)
        measured[d] = ((est - depth).abs() / depth).mean().item()
        stated = noisy_depth_absrel(d, sigma=lite.unet.pl_noise, sigma_per_m=lite.unet.pl_noise_per_m).item()
        assert abs(measured[d] / stated - 1) < 0.10, (d, measured[d], stated)
        # log error: zero mean, std s(d)
        log_err = torch.log(est / depth)
        s = lite.unet.pl_noise + lite.unet.pl_noise_per_m * d
        assert abs(log_err.std().item() / s - 1) < 0.1 and abs(log_err.mean().item()) < 0.2 * s
    assert measured[5.0] < measured[20.0] < measured[45.0]
    # the error is spatially correlated (a network errs by surfaces, not by pixels)
    err = torch.log(_noisy(torch.full((20, H, W), 20.0), list(range(20)), lite, frame_share=0.0) / 20.0)
    lag1 = (err[:, :, 1:] * err[:, :, :-1]).mean() / err.pow(2).mean()
    assert lag1 > 0.8


def test_iv_depth_smooths_boundaries_keeps_holes_and_is_seeded(lite):
    H, W = lite.image.input_hw
    step = torch.full((1, H, W), 10.0)
    step[:, :, W // 2:] = 40.0                                  # a car edge in front of a wall
    step[:, :5] = 0.0                                           # no depth (sky)
    blurred = _noisy(step, [0], lite, sigma=0.0, sigma_per_m=0.0)   # boundary model alone
    row = blurred[0, 40]
    assert (blurred[:, :5] == 0).all()
    assert torch.allclose(row[: W // 2 - 12], torch.tensor(10.0)) and torch.allclose(row[W // 2 + 12:], torch.tensor(40.0))
    ramp = row[W // 2 - 4: W // 2 + 4]
    assert ((ramp > 10.0 + 1e-3) & (ramp < 40.0 - 1e-3)).sum() >= 4     # intermediate depths at the edge
    assert (ramp[1:] >= ramp[:-1]).all()                                # monotone across it
    a = _noisy(step.repeat(2, 1, 1), [1, 2], lite)
    b = _noisy(step.repeat(2, 1, 1), [1, 3], lite)
    assert torch.equal(a[0], b[0]) and not torch.equal(a[1], b[1])
    with pytest.raises(ValueError, match="one seed per frame"):
        _noisy(step, [1, 2], lite)


def test_iv_depth_absrel_about_0_1_on_the_sample_frames(lite):
    """The config's error model on the rendered depth of the two sample frames: AbsRel about 0.1
    (the usual figure of monocular KITTI depth networks), averaged over 20 draws."""
    from pathlib import Path

    from ocsop_lite.data.dataset import SemanticKITTIDataset

    ds = SemanticKITTIDataset(Path(__file__).resolve().parents[1] / "data_samples" / "semantic_kitti", lite,
                              split=["00", "08"])
    rel = []
    for i in range(len(ds)):
        d = ds[i]["depth"][None]
        ok = d > 0
        for seed in range(20):
            rel.append(((_noisy(d, [seed], lite) - d).abs() / d)[ok].mean().item())
    absrel = sum(rel) / len(rel)
    assert 0.08 < absrel < 0.12, absrel


def _pooled_histogram_by_loops(depth, model, num_bins, h, w):
    """Reference of ``estimate_depth_probs``: per cell of an (h, w) grid over the image (adaptive
    pooling's cells: rows floor(i H / h) .. ceil((i + 1) H / h)), the share of its pixels whose
    depth lies in each bin, the bin found by scanning the bin edges."""
    import math

    from ocsop_lite.model.lifting import depth_bin_edges

    edges = depth_bin_edges(d_min=model.d_min, d_max=model.d_max, num_bins=num_bins,
                            spacing=model.depth_spacing).tolist()
    B, H, W = depth.shape
    out = torch.zeros(B, num_bins, h, w, dtype=torch.float64)
    for b in range(B):
        for i in range(h):
            r0, r1 = (i * H) // h, math.ceil((i + 1) * H / h)
            for j in range(w):
                c0, c1 = (j * W) // w, math.ceil((j + 1) * W / w)
                n = (r1 - r0) * (c1 - c0)
                for r in range(r0, r1):
                    for c in range(c0, c1):
                        d = float(depth[b, r, c])
                        for k in range(num_bins):
                            if edges[k] <= d < edges[k + 1]:
                                out[b, k, i, j] += 1.0 / n
    return out


def test_estimate_lifting_reads_the_estimate_histogram_and_not_the_edd_depth(lite):
    """edd.lift_depth="estimate": the lifting reads the per-cell histogram of the external depth
    (checked against a loop over cells, pixels and bin edges), so F3D is lift_features along
    it, changes with the estimate and not with the EDD's depth head; "edd" reads the EDD."""
    from ocsop_lite.config import override
    from ocsop_lite.model.lifting import lift_features

    cfg = override(lite, "edd.lift_depth", "estimate")
    model = build_model(cfg, "I").eval()
    assert model.lift_depth == "estimate" and build_model(lite, "I").lift_depth == "edd"
    batch = fake_batch(cfg, batch_size=2, seed=4)
    g = torch.Generator().manual_seed(5)
    H, W = cfg.image.input_hw
    ext = torch.rand(2, H, W, generator=g) * 70                       # some beyond d_max, some below d_min
    ext[:, :10] = 0                                                   # no estimate in the top rows (sky)
    batch["ext_depth"] = ext
    D = cfg.edd.depth_bins
    small = ext[:, :23, :31]                                          # the reference loop on a crop of the map
    for h, w in ((5, 7), (23, 31), (4, 9)):
        ref = _pooled_histogram_by_loops(small, model, D, h, w)
        got = model.estimate_depth_probs(small, [(h, w)], num_bins=D)[0]
        assert torch.allclose(got.double(), ref, atol=1e-6)
    with torch.no_grad():
        depth_logits, content = model.edd(batch["img"])
        probs = model.estimate_depth_probs(ext, [c.shape[-2:] for c in content], num_bins=D)
        assert float(probs[0][:, :, 0].abs().max()) == 0.0                       # the sky row of the finest scale
        ref_f3d = lift_features(content, probs, proj_uv=batch["proj_uv"], proj_depth=batch["proj_depth"],
                                fov_mask=batch["fov_mask"], dims=model.lift_dims, img_w=model.crop_wh[0],
                                img_h=model.crop_wh[1], d_min=model.d_min, d_max=model.d_max,
                                spacing=model.depth_spacing)
        f3d = model(batch, stage=1)["f3d"]
        assert torch.equal(f3d, ref_f3d)
        for p in model.edd.depth_decoder.parameters():               # the EDD's depth head is not read
            p.add_(torch.randn(p.shape, generator=g))
        assert torch.equal(model(batch, stage=1)["f3d"], f3d)
        assert not torch.equal(model({**batch, "ext_depth": ext * 0.9}, stage=1)["f3d"], f3d)
        edd_model = build_model(lite, "I").eval()
        edd_model.load_state_dict(model.state_dict())
        assert not torch.equal(edd_model(batch, stage=1)["f3d"], f3d)


def test_estimate_lifting_needs_a_depth_and_a_known_name(lite):
    from ocsop_lite.config import override, validate

    model = build_model(override(lite, "edd.lift_depth", "estimate"), "III").eval()
    batch = fake_batch(lite)
    del batch["depth"]
    with pytest.raises(ValueError, match="depth"):
        model(batch, stage=1)
    with pytest.raises(ValueError, match="lift_depth"):
        validate(override(lite, "edd.lift_depth", "lidar"))
    assert build_model(override(lite, "edd.lift_depth", "estimate"), "IV").lift_depth == "edd"   # IV has no lifting


def test_bev_pool_reaches_the_head_and_is_validated(lite):
    """det.bev_pool goes from the config to setting I's and II's head; III has none; an unknown
    name is refused by validate, naming the field."""
    from ocsop_lite.config import override, validate

    heights = override(lite, "det.bev_pool", "heights")
    Z = lite.grid.lift_dims[2]
    for setting in ("I", "II"):
        det = build_model(heights, setting).detector
        assert det.bev_pool == "heights" and det.heights == Z
        assert det.bev_cnn[0].weight.shape[1] == Z * build_model(lite, setting).detector.bev_cnn[0].weight.shape[1]
    assert build_model(lite, "I").detector.bev_pool == "mean"
    with pytest.raises(ValueError, match="det.bev_pool"):
        validate(override(lite, "det.bev_pool", "max"))
    from ocsop_lite.config import BEV_POOLS
    from ocsop_lite.model.detector import BEV_POOLS as MODEL_BEV_POOLS   # detector.py depends on torch only
    assert BEV_POOLS == MODEL_BEV_POOLS
