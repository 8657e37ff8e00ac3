"""transnet_learned: TransNet with a learned state classifier (beyond the paper; docs/models.md). The mixed
kernels go through the same planner and filter as TransNet's, so the tests check the classifier, the mixing,
gradients on both backends, and that a classifier fixed to the one-hot of c(s) is TransNet exactly."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch.func import functional_call

from transnet.errors import TransnetError
from transnet.models import ModelConfig, PlanContext, build_model, count_parameters
from transnet.models.transition import LearnedTransitionModel, class_map
from transnet.training.config import TrainConfig

from test_models import random_inputs, random_maps

torch.set_num_threads(1)
BACKENDS = ["fused", "tensor"]


def learned64(seed=0, **kw):
    return build_model(ModelConfig(kind="transnet_learned", **kw), seed=seed).double()


def handcoded_classifier_(module: LearnedTransitionModel) -> None:
    """Classifier weights whose argmax is c(s) = f_N + 2 f_S + 4 f_E + 8 f_W on binary maps: four hidden units
    read the N, S, E, W taps of the 3x3 patch (ReLU is the identity on 0/1), and the logit of class c counts the
    neighbours that agree with c's bits (4 for c = c(s), at most 3 otherwise)."""
    taps = (1, 7, 5, 3)  # N, S, E, W in the row-major 3x3 patch
    conv0, conv1 = module.classifier.conv0, module.classifier.conv1
    assert conv0.out_channels == 4 and module.num_classes == 16
    with torch.no_grad():
        conv0.weight.zero_()
        conv0.bias.zero_()
        for d, tap in enumerate(taps):
            conv0.weight.view(4, 9)[d, tap] = 1
        bits = torch.tensor([[(c >> d) & 1 for d in range(4)] for c in range(16)], dtype=conv1.weight.dtype)
        conv1.weight.copy_((2 * bits - 1).view(16, 4, 1, 1))
        conv1.bias.copy_((1 - bits).sum(1))


def copy_shared_(dst, src) -> None:
    """Every parameter of TransNet ``src`` (f_R, f_Z, f_O, f_pi and the 16 class kernels) into ``dst``."""
    state = {k: v for k, v in src.state_dict().items()}
    missing, unexpected = dst.load_state_dict(state, strict=False)
    assert not unexpected and all(k.startswith("transition.classifier.") for k in missing)


# --- configuration and size -------------------------------------------------------------------------------

def test_parameter_count_and_the_papers_formula():
    cfg = ModelConfig(kind="transnet_learned")
    assert cfg.num_classes == 16
    net = build_model(cfg)
    k_c, h_c, classes, actions = 3, 32, 16, 5
    classifier = k_c * k_c * h_c + h_c + h_c * classes + classes  # conv (+ bias), per-cell layer (+ bias)
    assert count_parameters(net.transition.classifier) == classifier == 848
    assert count_parameters(net) == count_parameters(build_model(ModelConfig(kind="transnet"))) + classifier == 10381
    # the paper's k_c^2 h_c + h_c |S| + k^2 |C| has a fully connected layer over all |S| states; ours is per cell
    assert count_parameters(build_model(ModelConfig(kind="transnet_learned", classifier_hidden=8, learned_classes=4,
                                                    classifier_kernel=5))) == 8183 - 2 * 9 * actions + \
        2 * 9 * actions * 4 + (25 * 8 + 8 + 8 * 4 + 4)


def test_config_keeps_other_kinds_records_unchanged():
    # the saved model_config / config.json of QMDP-Net and TransNet runs (their resume identity) has no new keys
    assert "learned_classes" not in ModelConfig(kind="transnet").to_dict()
    learned = ModelConfig(kind="transnet_learned", learned_classes=8, class_assignment="gumbel")
    assert ModelConfig.from_dict(learned.to_dict()) == learned and learned.num_classes == 8
    assert "class_assignment" not in TrainConfig(data="x", model="transnet", seed=0).to_dict()
    train = TrainConfig(data="x", model="transnet_learned", seed=0, classifier_hidden=8)
    assert train.to_dict()["classifier_hidden"] == 8 and train.learned_options() == {"classifier_hidden": 8}
    with pytest.raises(TransnetError, match="only apply to model transnet_learned"):
        TrainConfig(data="x", model="transnet", seed=0, learned_classes=4).learned_options()
    with pytest.raises(TransnetError, match="class_assignment"):
        ModelConfig(kind="transnet_learned", class_assignment="hard")
    with pytest.raises(TransnetError, match="classifier_kernel"):
        ModelConfig(kind="transnet_learned", classifier_kernel=4)


# --- the classifier --------------------------------------------------------------------------------------

def test_distinct_patches_are_the_cells_patches_padded_with_obstacles():
    module = LearnedTransitionModel(5, 16, 1).double()
    image = random_maps(3, 6, 7, seed=1)
    image[0, 0, 0] = 0  # a free corner: its out-of-grid taps must read 1
    cols, inverse = module.patches(image)
    padded = torch.nn.functional.pad(image.unsqueeze(1), (1, 1, 1, 1), value=1.0)
    every = torch.nn.functional.unfold(padded, 3).transpose(1, 2).reshape(-1, 9)
    assert torch.equal(cols[inverse.view(-1)], every)
    assert cols.shape[0] == torch.unique(every, dim=0).shape[0]
    assert torch.equal(every[0], torch.tensor([1, 1, 1, 1, 0, image[0, 0, 1], 1, image[0, 1, 0], image[0, 1, 1]],
                                              dtype=every.dtype))
    # inputs that are not integers 0..M: one row per cell
    cols, inverse = module.patches(image * 0.5)
    assert cols.shape[0] == image.numel() and torch.equal(inverse.view(-1), torch.arange(image.numel()))


@pytest.mark.parametrize("max_feature, kernel", [(2, 3), (1, 5), (2, 5)])
@pytest.mark.parametrize("backend", BACKENDS)
def test_distinct_patches_for_v2_images_and_wider_classifiers(monkeypatch, max_feature, kernel, backend):
    monkeypatch.setenv("TRANSNET_KERNELS", backend)
    module = LearnedTransitionModel(5, 16, max_feature, kernel=kernel).double()
    g = torch.Generator().manual_seed(kernel + max_feature)
    image = torch.randint(0, max_feature + 1, (3, 6, 7), generator=g).double()
    cols, inverse = module.patches(image)
    r = kernel // 2
    padded = torch.nn.functional.pad(image.unsqueeze(1), (r, r, r, r), value=1.0)
    every = torch.nn.functional.unfold(padded, kernel).transpose(1, 2).reshape(-1, kernel * kernel)
    assert torch.equal(cols[inverse.view(-1)], every) and cols.shape[0] == torch.unique(every, dim=0).shape[0]


def test_class_probabilities_sum_to_one_per_cell_and_mixed_kernels_to_one_per_tap_set():
    net = learned64(seed=2)
    image = random_maps(4, 7, 6, seed=2)
    probs = net.transition.class_probabilities(image)
    assert probs.shape == (4, 16, 7, 6) and torch.all(probs >= 0)
    assert torch.allclose(probs.sum(1), torch.ones(4, 7, 6, dtype=probs.dtype), atol=1e-12)
    index, planner, filt = net.transition.kernels(image)
    assert index.shape == image.shape and int(index.max()) < planner.shape[0] == filt.shape[0]
    for table in (planner, filt):
        assert torch.allclose(table.sum(-1), torch.ones(table.shape[:2], dtype=table.dtype), atol=1e-12)
    # the mixture of a cell is sum_c p(c|s) K[a, c]
    cell = (1, 3, 2)
    expected = torch.einsum("c,can->an", probs[cell[0], :, cell[1], cell[2]], net.transition.planner_table())
    assert torch.allclose(planner[index[cell]], expected, atol=1e-12)
    assert torch.equal(net.transition.classes(image), probs.argmax(1))


def test_handcoded_classifier_recovers_c_of_s():
    net = learned64(classifier_hidden=4)
    handcoded_classifier_(net.transition)
    image = random_maps(5, 8, 9, seed=3, p=0.4)
    assert torch.equal(net.transition.classes(image), class_map(image, 1))


# --- equal to TransNet with the classifier fixed to the one-hot of c(s) -------------------------------------

def _forward_and_grads(net, inputs):
    maps, goal, b0, actions, obs = inputs
    net.zero_grad()
    logits, belief = net(maps, goal, b0, torch.ones(maps.shape[0]), actions, obs, b0, k=6)
    (logits * torch.linspace(-1, 1, logits.numel(), dtype=logits.dtype).view_as(logits)).sum().backward()
    grads = {k: p.grad.clone() for k, p in net.named_parameters() if not k.startswith("transition.classifier.")}
    return logits.detach(), belief, grads


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("how", ["straight_through", "soft"])
def test_classifier_fixed_to_the_onehot_of_c_of_s_is_transnet(monkeypatch, backend, exact, how):
    monkeypatch.setenv("TRANSNET_KERNELS", backend)
    transnet = build_model(ModelConfig(kind="transnet", exact_belief=exact), seed=5).double()
    learned = learned64(seed=6, exact_belief=exact, classifier_hidden=4, class_assignment=how)
    copy_shared_(learned, transnet)
    module = learned.transition
    if how == "straight_through":  # real classifier weights: argmax = c(s), the forward uses its exact one-hot
        handcoded_classifier_(module)
    else:  # soft mixing with p(c|s) = the one-hot of c(s)
        def onehot_probabilities(cols):
            c = cols[:, 1] + 2 * cols[:, 7] + 4 * cols[:, 5] + 8 * cols[:, 3]
            return torch.nn.functional.one_hot(c.long(), 16).to(cols.dtype)
        monkeypatch.setattr(module, "patch_probabilities", onehot_probabilities)
    inputs = random_inputs(4, 7, 8, 3, seed=7)
    ref_logits, ref_belief, ref_grads = _forward_and_grads(transnet, inputs)
    logits, belief, grads = _forward_and_grads(learned, inputs)
    assert torch.equal(logits, ref_logits) and torch.equal(belief, ref_belief)
    assert grads.keys() == ref_grads.keys()
    for name in grads:  # the kernels' gradient reaches them through the mixing: same sums, another order
        assert torch.allclose(grads[name], ref_grads[name], rtol=1e-10, atol=1e-12), name


# --- gradients -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_through_classifier_mixing_planner_and_filter(monkeypatch, backend):
    monkeypatch.setenv("TRANSNET_KERNELS", backend)
    net = learned64(seed=8, classifier_hidden=3, learned_classes=4, infomax_weight=0.0)  # the logits' own gradient
    with torch.no_grad():  # no cell exactly at ReLU's kink (all-free patches would sit at a zero bias)
        net.transition.classifier.conv0.bias.uniform_(0.1, 0.5)
    maps, goal, b0, actions, obs = random_inputs(2, 4, 5, 2, seed=9)
    names = [k for k, _ in net.named_parameters() if k.startswith("transition.")]
    params = {k: p.detach().clone().requires_grad_() for k, p in net.named_parameters() if k in names}

    def logits(*values):
        out, _ = functional_call(net, dict(zip(names, values)), (maps, goal, b0, torch.ones(2), actions, obs, b0),
                                 {"k": 3})
        return out

    assert torch.autograd.gradcheck(logits, tuple(params[k] for k in names))


def test_either_backend_gives_the_same_logits_and_gradients(monkeypatch):
    inputs = random_inputs(3, 6, 6, 4, seed=10)
    results = []
    for backend in BACKENDS:
        monkeypatch.setenv("TRANSNET_KERNELS", backend)
        net = learned64(seed=11)
        logits, _, grads = _forward_and_grads(net, inputs)
        grads.update({k: p.grad.clone() for k, p in net.named_parameters() if k.startswith("transition.classifier.")})
        results.append((logits, grads))
    (l0, g0), (l1, g1) = results
    assert torch.allclose(l0, l1, rtol=1e-10, atol=1e-12)
    for name in g0:
        assert g0[name].abs().sum() > 0, name
        assert torch.allclose(g0[name], g1[name], rtol=1e-8, atol=1e-12), name


def test_the_infomax_term_is_added_to_the_loss_and_reaches_only_the_classifier():
    maps, goal, b0, actions, obs = random_inputs(3, 6, 6, 2, seed=15)
    grads = []
    for weight in (0.3, 0.0):
        net = learned64(seed=16, infomax_weight=weight)
        logits, _ = net(maps, goal, b0, torch.ones(3), actions, obs, b0, k=4)
        loss = logits.square().mean()
        if weight == 0.0:  # the same loss written out: imitation + weight * infomax
            cols, inverse = net.transition.patches(maps)
            loss = loss + 0.3 * net.transition.infomax(net.transition.patch_probabilities(cols), inverse)
        loss.backward()
        grads.append({k: p.grad for k, p in net.named_parameters()})
        if weight:
            info = float(net.transition.last_infomax.detach())
            assert -torch.log(torch.tensor(16.0)) <= info <= 0
    for name in grads[0]:
        assert torch.allclose(grads[0][name], grads[1][name], rtol=1e-10, atol=1e-13), name
    net.eval()  # no term outside training
    net(maps, goal, b0, torch.ones(3), actions, obs, b0, k=4)
    assert net.transition.last_infomax is None
    # confident, evenly used classes minimise it: -log |C|
    probs = torch.eye(4, dtype=torch.float64)
    assert float(net.transition.infomax(probs, torch.arange(4))) == pytest.approx(-float(torch.log(torch.tensor(4.0))))
    assert float(net.transition.infomax(probs[[0, 0]], torch.arange(2))) == pytest.approx(0.0)


@pytest.mark.parametrize("how", ["straight_through", "gumbel"])
def test_hard_assignments_use_one_class_per_cell_and_still_train_the_classifier(how):
    net = learned64(seed=12, class_assignment=how)
    image = random_maps(3, 6, 6, seed=12)
    cols, _ = net.transition.patches(image)
    net.train()
    weights = net.transition.assignment_weights(cols)
    assert torch.all((weights == 0) | (weights == 1)) and torch.all(weights.sum(1) == 1)
    maps, goal, b0, actions, obs = random_inputs(3, 6, 6, 2, seed=12)
    logits, _ = net(maps, goal, b0, torch.ones(3), actions, obs, b0, k=4)
    logits.sum().backward()
    assert net.transition.classifier.conv1.weight.grad.abs().sum() > 0
    net.eval()  # eval: the argmax class, deterministically (gumbel draws only while training)
    expected = torch.nn.functional.one_hot(net.transition.patch_probabilities(cols).argmax(1), 16).double()
    assert torch.equal(net.transition.assignment_weights(cols), expected)


# --- the stepwise API -------------------------------------------------------------------------------------

def test_plan_context_update_merges_the_per_batch_kernel_tables():
    net = learned64(seed=13)
    maps, goal, b0, actions, obs = random_inputs(5, 6, 6, 1, seed=13)
    other_maps = random_maps(5, 6, 6, seed=14)
    where = torch.tensor([1, 3])
    merged_maps = maps.clone()
    merged_maps[where] = other_maps[where]
    with torch.no_grad():
        ctx = net.plan(maps, goal).update(where, net.plan(other_maps[where], goal[where]))
        ref = net.plan(merged_maps, goal)
        assert isinstance(ctx, PlanContext) and ctx.kernels_per_patch
        assert torch.allclose(ctx.filter_kernels[ctx.classes], ref.filter_kernels[ref.classes], atol=1e-14)
        b, b_ref = net.belief_step(ctx, b0, actions[:, 0], obs[:, 0]), net.belief_step(ref, b0, actions[:, 0], obs[:, 0])
        assert torch.allclose(b, b_ref, atol=1e-14)
        assert torch.allclose(net.policy(ctx, b), net.policy(ref, b_ref), atol=1e-12)
        sub = ctx.index(torch.tensor([3, 0]))
        assert torch.allclose(net.belief_step(sub, b0[[3, 0]], actions[[3, 0], 0], obs[[3, 0], 0]), b[[3, 0]], atol=1e-14)


def test_training_config_reaches_the_model(tmp_path):
    from transnet.training.trainer import resolve_model_config

    class Data:  # the part of TrajectoryData resolve_model_config reads
        max_image_value, meta, path = 1, {"domain": "grid10_s"}, "x"

    cfg = TrainConfig(data="x", model="transnet_learned", seed=0, learned_classes=8, class_assignment="straight_through")
    model_config = ModelConfig.from_dict(resolve_model_config(cfg, Data()))
    assert model_config.kind == "transnet_learned" and model_config.num_classes == 8
    assert model_config == dataclasses.replace(ModelConfig(kind="transnet_learned"), learned_classes=8,
                                               class_assignment="straight_through")


# --- what it learned: class maps, contingency, figure --------------------------------------------------------

def _scenario_file(path, maps):
    import numpy as np

    from transnet.data.format import ScenarioSet, write_scenarios

    n, H, W = maps.shape
    b0 = np.full((n, H, W), 1.0 / (H * W), np.float32)
    write_scenarios(path, ScenarioSet(
        meta=dict(domain="grid10_s", H=H, W=W, p_move=0.8, p_obs=0.9, limit=40, K=6, seed=0), maps=maps,
        scen_env=np.arange(n, dtype=np.int32), scen_start=np.zeros(n, np.int32), scen_goal=np.ones(n, np.int32),
        scen_b0=b0, scen_seed=np.arange(1, n + 1, dtype=np.uint64)))


def test_contingency_of_the_handcoded_classifier_is_one_to_one(tmp_path):
    from PIL import Image

    from transnet.figures import learned

    net = build_model(ModelConfig(kind="transnet_learned", classifier_hidden=4), seed=0)
    handcoded_classifier_(net.transition)
    ckpt = tmp_path / "best.pt"
    torch.save({"model_config": net.cfg.to_dict(), "state_dict": net.state_dict(), "epoch": 3, "train_seconds": 1.0,
                "kind": "best"}, ckpt)
    maps = random_maps(6, 8, 8, seed=20, p=0.35).numpy().astype("uint8")
    _scenario_file(tmp_path / "scen.npz", maps)
    cm = learned.class_maps(ckpt, tmp_path / "scen.npz")
    assert (cm.learned == cm.handcoded).all()
    ct = learned.contingency(cm)
    assert ct.counts.sum() == int((maps == 0).sum())
    assert ct.counts.trace() == ct.counts.sum()  # learned class j holds exactly the cells of c(s) = j
    assert ct.mutual_information == pytest.approx(ct.handcoded_entropy) and ct.mutual_information > 1
    assert set(ct.splits[ct.counts.sum(1) > 0]) == {1}
    md = learned.contingency_markdown(ct)
    assert "Mutual information I(c(s); learned)" in md and "| c(s) | blocked | cells | splits |" in md
    written = learned.run_learned_classes(ckpt, tmp_path / "scen.npz", tmp_path / "classes.png", maps=3, title="t",
                                          pdf=True, csv=tmp_path / "ct.csv", md=tmp_path / "ct.md")
    assert [p.name for p in written] == ["classes.png", "classes.pdf", "ct.csv", "ct.md"]
    with Image.open(tmp_path / "classes.png") as im:
        assert im.size == (round((2.0 * 3 + 5.2) * 150), round(4.8 * 150))
    rows = (tmp_path / "ct.csv").read_text().splitlines()
    assert rows[0].startswith("handcoded,blocked,learned_0") and len(rows) == 17


def test_learned_classes_reject_other_kinds(tmp_path):
    from transnet.figures import learned

    net = build_model(ModelConfig(kind="transnet"), seed=0)
    torch.save({"model_config": net.cfg.to_dict(), "state_dict": net.state_dict(), "epoch": 1, "train_seconds": 1.0,
                "kind": "best"}, tmp_path / "tn.pt")
    _scenario_file(tmp_path / "scen.npz", random_maps(2, 5, 5, seed=1).numpy().astype("uint8"))
    with pytest.raises(TransnetError, match="need transnet_learned"):
        learned.class_maps(tmp_path / "tn.pt", tmp_path / "scen.npz")


# --- the extension table ----------------------------------------------------------------------------------

def test_extension_table_has_table1s_columns_and_pending_cells(tmp_path):
    from test_tables import summary, train_log

    from transnet.tables.aggregate import aggregate, parse_entry, read_tidy, write_tidy
    from transnet.tables.render import render_table

    entries = [f"table=extension,domain=grid10_s_n1000,agent=expert,group=converged,seed=0,"
               f"summary={summary(tmp_path / 'e.csv', 96.0, 14.5, 6.9)}"]
    for i, agent in enumerate(("qmdpnet", "transnet", "transnet_learned")):
        best = summary(tmp_path / f"{agent}_best.csv", 30.0 + 10 * i, 20.0, 15.0, epoch=150)
        snap = summary(tmp_path / f"{agent}_snap.csv", 20.0 + i, 22.0, 17.0, epoch=50, seconds=123.4)
        log = train_log(tmp_path / f"{agent}_log.csv", 200)
        entries += [f"table=extension,domain=grid10_s_n1000,agent={agent},group=converged,seed=0,summary={best},log={log}",
                    f"table=extension,domain=grid10_s_n1000,agent={agent},group=snapshot,seed=0,summary={snap}",
                    f"table=extension,domain=maze9_s_n1000,agent={agent},group=converged,seed=0,"
                    f"summary={tmp_path / 'missing.csv'},log={log}"]
    tidy = aggregate([parse_entry(e) for e in entries], allow_pending=True)
    write_tidy(tidy, tmp_path / "tidy.csv")
    tidy = read_tidy(tmp_path / "tidy.csv")
    learned = tidy[(tidy.agent == "transnet_learned") & (tidy.domain == "grid10_s_n1000")].set_index("column").value
    assert learned["conv_sr"] == 50.0 and learned["conv_epochs"] == 200 and learned["snap_time"] == pytest.approx(123.4)
    assert set(tidy[tidy.domain == "maze9_s_n1000"].status) == {"pending"}
    tex = render_table(tidy, "extension", run="extension")
    assert "TransNet-L & 200 & 50.0 & 20.0 & 15.0 & 123 & 50 & 22.0 & 22.0 & 17.0" in tex
    assert "Grid 10x10 S, 1,000 traj." in tex and "Maze 9x9 S, 1,000 traj." in tex and "pending" in tex
    assert tex.index("Grid 10x10 S, 1,000") < tex.index("Maze 9x9 S, 1,000")
    assert "5,000" not in tex  # only the configured rows


# --- the extension config and its DAG -----------------------------------------------------------------------

def test_extension_config_is_valid_and_its_dag_trains_all_three_models(tmp_path_factory):
    import test_workflow as wf

    raw = wf.load_yaml(wf.CONFIGS / "extension.yaml")
    filled = wf.validate_with_defaults(raw)
    assert raw["run"] == "extension" and filled["tables"] == ["extension"] and filled["extension"]["envs"] == [200, 1000]
    assert filled["eval"]["envs"] * filled["eval"]["per_env"] == 500 and filled["train"]["max_epochs"] == 200
    workdir = wf.workdir.__wrapped__(tmp_path_factory)
    res = wf.snakemake(workdir, "-n", "-p", "--configfile", "workflow/configs/extension.yaml")
    assert wf.job_counts(res.stdout) == {
        "generate_dataset": 4, "generate_scenarios": 2, "train_policy": 8, "train_learned_policy": 4,
        "evaluate_expert": 2, "evaluate_policy": 24, "aggregate_extension": 1, "render_extension": 1, "all": 1}
    out = res.stdout
    assert "--model transnet_learned --out-dir results/extension/models/maze9_s/transnet_learned/n5000/s0" in out
    assert "eval/grid10_s/grid10_s/transnet_learned/n1000/s0/epoch_0050/summary.csv" in out
    assert "eval/grid10_s/grid10_s/qmdpnet/n5000/s0/epoch_0100/summary.csv" in out
    assert "--domain maze9_s --envs 100 --per-env 5 --split eval --seed 1000" in out
    assert "figures learned-classes" in out and "table=extension,domain=maze9_s_n5000,agent=transnet_learned" in out
    assert "results/extension/tables/table1_main.tex" not in out  # no paper table in this config
