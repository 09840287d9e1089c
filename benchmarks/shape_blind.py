"""The shape network on a post-extraction recording whose physics gtkit.sim did not write.

``render`` writes a recording in the layout a real rig gives (``REC/<run>/run.json``,
``fbg.csv`` at 100 Hz, ``markers.parquet`` at 15 Hz) from its own model, written apart from
gtkit.sim:

* a planar Kirchhoff rod (35 mm, 30 markers 1.2 mm apart) with a random stiffness profile (a
  smooth trend times a notch ripple), bent by a tendon whose tension falls along the rod by
  capstan friction (exp(-mu theta) when pulling, exp(+mu theta) when releasing: hysteresis);
* a frictionless peg (base / centre / tip, left / right) solved as a contact force that keeps
  the rod outside it (fixed point on the moment, bisection on the force);
* two fibres at their own offsets (not opposite exactly), four 3 mm gratings whose positions,
  strain gains and a small axial (tendon compression) strain are drawn per rig, a common
  temperature drift and a small inter-fibre gradient, 1 pm noise quantised to 0.1 pm;
* markers triangulated with 0.015 mm noise in a camera frame the bending plane is tilted in.

``score`` builds the table with gtkit, trains gtkit's default model, evaluates it, and trains
the plain recipe of the paper's method (min-max inputs, standardised outputs, Adam 1e-3,
batch 256, early stop on a random 10 % with patience 10, MC mean K = 100) beside it.

Seeds: ``--seed validation`` / ``validation2`` / ``validation3`` (look and tune: 501, 503, 505,
different draws of the same physics), ``--seed test`` (only report).
Usage: python benchmarks/shape_blind.py --seed validation|validation2|validation3|test --out DIR [--scale 1.0]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
SEEDS = {"validation": 501, "validation2": 503, "validation3": 505, "test": 902}
N_MARKERS = 30
SPACING_MM = 1.2
LENGTH_MM = 36.0
DS = 0.2
S = np.arange(0.0, LENGTH_MM + DS / 2, DS)
TUBE_R = 3.0
PEG_R = 2.0
CAMERA_HZ, FBG_HZ = 15.0, 100.0
OOD = ("centre_left", "tip_left")
TRAIN = ("freespace", "base_left", "base_right", "centre_right", "tip_right", "freespace")
TEST = ("freespace", "base_left", "base_right", "centre_right", "tip_right", *OOD, "freespace")


def shape(moment: np.ndarray, ei: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angles (rad) and points ``(len(S), 2)`` mm of the rod for a moment profile (N mm)."""
    kappa = moment / ei
    theta = np.concatenate([[0.0], np.cumsum((kappa[1:] + kappa[:-1]) / 2 * DS)])
    c, s = np.cos(theta), np.sin(theta)
    x = np.concatenate([[0.0], np.cumsum((c[1:] + c[:-1]) / 2 * DS)])
    y = np.concatenate([[0.0], np.cumsum((s[1:] + s[:-1]) / 2 * DS)])
    return theta, np.stack([x, y], 1)


def solve(tension, side, mu, pulling, ei, d_mm, peg, f_guess=0.0):
    """The rod for a tendon tension (N) on ``side`` (+1 left): curvature ``(len(S),)`` 1/mm,
    points ``(len(S), 2)`` mm and the peg's contact force (N, 0 without contact)."""
    theta = np.zeros_like(S)
    sign = -1.0 if pulling else 1.0  # friction: tension falls along the rod when pulling

    def moment_free(theta):
        return side * tension * d_mm * np.exp(sign * mu * np.abs(theta))

    for _ in range(4):
        m = moment_free(theta)
        theta, pts = shape(m, ei)
    if peg is None:
        return m / ei, pts, 0.0
    centre = np.asarray(peg)

    def with_force(f):
        th, p = theta, pts
        for _ in range(8):
            d = p - centre
            dist = np.linalg.norm(d, axis=1)
            k = int(np.argmin(dist))
            force = f * d[k] / max(dist[k], 1e-9)
            lever = p[k][None] - p  # moment of the contact force about each section (s < s_c)
            mc = lever[:, 0] * force[1] - lever[:, 1] * force[0]
            mc[k:] = 0.0
            m = moment_free(th) + mc
            th, p = shape(m, ei)
        return (TUBE_R + PEG_R) - np.linalg.norm(p - centre, axis=1).min(), m, p

    pen, m, p = with_force(0.0)
    if pen <= 0:
        return m / ei, p, 0.0
    # bracket around the previous frame's force (the motion is quasi-static), then bisect
    lo, hi = (0.7 * f_guess, 1.4 * f_guess) if f_guess > 0 else (0.0, 1.0)
    if lo > 0 and with_force(lo)[0] <= 0:
        lo = 0.0
    while with_force(hi)[0] > 0 and hi < 1e3:
        lo, hi = hi, hi * 2
    for _ in range(11):
        mid = (lo + hi) / 2
        if with_force(mid)[0] > 0:
            lo = mid
        else:
            hi = mid
    _, m, p = with_force(hi)
    return m / ei, p, hi


def draw_rig(rng) -> dict:
    trend = (
        1.0
        + rng.uniform(-0.35, 0.35) * (S / LENGTH_MM - 0.5)
        + rng.uniform(-0.15, 0.15) * np.sin(np.pi * S / LENGTH_MM)
    )
    notch = 1.0 + rng.uniform(0.05, 0.2) * np.cos(
        2 * np.pi * S / rng.uniform(1.0, 1.6) + rng.uniform(0, 6.3)
    )
    first = rng.uniform(4.0, 7.0)
    return dict(
        ei=rng.uniform(800.0, 1400.0) * trend * notch,  # N mm^2
        d_mm=2.5,
        mu=rng.uniform(0.05, 0.25),
        gratings_mm=first + 8.0 * np.arange(4) + rng.normal(0, 0.3, 4),
        offsets_mm=(rng.uniform(0.08, 0.13), -rng.uniform(0.08, 0.13)),
        gains=rng.uniform(0.9, 1.1, (2, 4)),
        axial=rng.uniform(0.5, 2.0) * 1e-6,  # strain per N of tension
        bragg=np.array([[1530.0, 1545.0, 1560.0, 1575.0], [1530.3, 1545.4, 1559.7, 1574.6]]),
        tilt=rng.uniform(-0.05, 0.05, 2),
        t_max=rng.uniform(12.0, 18.0),  # N at full bend (tip angle ~ 60-110 deg)
        peg_kappa=rng.uniform(0.012, 0.025),  # contact starts at about this curvature
    )


def peg_for(experiment: str, rig: dict, rng):
    if experiment == "freespace":
        return None, 0.0
    where, side = experiment.split("_")
    s_p = {"base": 9.0, "centre": 18.0, "tip": 28.0}[where] + rng.uniform(-1.5, 1.5)
    sd = 1.0 if side == "left" else -1.0
    k0 = rig["peg_kappa"] * rng.uniform(0.85, 1.15)
    th = k0 * s_p
    on = np.array([np.sin(th) / k0, (1 - np.cos(th)) / k0 * sd])
    normal = np.array([-np.sin(th), sd * np.cos(th)])  # towards the centre of curvature
    return on + (TUBE_R + PEG_R) * normal, sd


def run_signals(rig: dict, experiment: str, duration_s: float, rng) -> dict:
    """Cable tension over time (bends alternating left/right) and the rod at every FBG sample."""
    t_fbg = np.arange(0.0, duration_s, 1.0 / FBG_HZ)
    peg, _ = peg_for(experiment, rig, rng)
    tension = np.zeros_like(t_fbg)
    side = np.ones_like(t_fbg)
    t0, direction = 2.0, float(rng.choice([-1.0, 1.0]))
    while t0 < duration_s - 3:
        length = rng.uniform(8.0, 14.0)
        amp = rng.uniform(0.5, 1.0) * rig["t_max"]
        m = (t_fbg >= t0) & (t_fbg < t0 + length)
        ph = (t_fbg[m] - t0) / length
        tension[m] = amp * np.sin(np.pi * ph) ** 2
        side[m] = direction
        t0 += length + rng.uniform(0.5, 2.0)
        direction = -direction
    pulling = np.gradient(tension) >= 0
    # solve on a 20 Hz grid and interpolate the curvature (the rod is quasi-static)
    grid = np.arange(0, len(t_fbg), 5)
    kap = np.zeros((len(grid), len(S)))
    pts = np.zeros((len(grid), len(S), 2))
    f = 0.0
    for j, i in enumerate(grid):
        kap[j], pts[j], f = solve(
            tension[i], side[i], rig["mu"], bool(pulling[i]), rig["ei"], rig["d_mm"], peg, f
        )
    return dict(t=t_fbg, tension=tension, grid_t=t_fbg[grid], kappa=kap, points=pts)


def fbg_log(rig: dict, sig: dict, rng, temp0: float) -> np.ndarray:
    """``(T, 8)`` nm peak wavelengths at the FBG samples."""
    k = np.stack([np.interp(sig["t"], sig["grid_t"], sig["kappa"][:, j]) for j in range(len(S))], 1)
    out = np.zeros((len(sig["t"]), 8))
    temp = temp0 + np.cumsum(rng.normal(0, 0.002, len(sig["t"])))  # K, slow drift
    for c in range(2):
        for g in range(4):
            m = np.abs(S - rig["gratings_mm"][g]) <= 1.5
            kbar = k[:, m].mean(1)
            eps = rig["offsets_mm"][c] * kbar * rig["gains"][c, g] - rig["axial"] * sig["tension"]
            grad = 0.02 * c  # K, inter-fibre gradient
            lam = rig["bragg"][c, g] * (1 + 0.78 * eps + 6.7e-6 * (temp + grad))
            noise = rng.normal(0, 0.001, len(lam))
            out[:, c * 4 + g] = np.round((lam + noise) * 1e4) / 1e4
    return out


def write_run(
    root: Path, name: str, experiment: str, split: str, rig: dict, rng, duration_s: float
) -> int:
    import pyarrow as pa
    import pyarrow.parquet as pq

    d = root / name
    d.mkdir(parents=True, exist_ok=True)
    sig = run_signals(rig, experiment, duration_s, rng)
    lam = fbg_log(rig, sig, rng, temp0=rng.uniform(-0.5, 0.5))
    t_fbg = sig["t"] + rng.normal(0, 0.0005, len(sig["t"]))
    with open(d / "fbg.csv", "w") as fh:
        fh.write("t," + ",".join(f"ch{c}_p{g}" for c in (1, 2) for g in range(1, 5)) + "\n")
        for i in range(len(t_fbg)):
            fh.write(f"{t_fbg[i]:.6f}," + ",".join(f"{v:.4f}" for v in lam[i]) + "\n")
    t_cam = np.arange(0.03, duration_s - 0.1, 1.0 / CAMERA_HZ) + rng.normal(0, 0.002)
    s_m = SPACING_MM * np.arange(N_MARKERS)  # marker 1 at the base
    ax, ay = rig["tilt"]
    rot = np.array([[1, 0, ax], [0, 1, ay], [-ax, -ay, 1.0]])
    origin = np.array([10.0, -5.0, 300.0])
    rows = {k: [] for k in ("frame", "t", "marker", "x", "y", "z", "status")}
    for fi, tc in enumerate(t_cam):
        j = min(int(np.searchsorted(sig["grid_t"], tc)), len(sig["grid_t"]) - 1)
        j0 = max(j - 1, 0)
        w = 0.0 if j == j0 else (tc - sig["grid_t"][j0]) / (sig["grid_t"][j] - sig["grid_t"][j0])
        p2 = (1 - w) * sig["points"][j0] + w * sig["points"][j]
        pm = np.stack([np.interp(s_m, S, p2[:, 0]), np.interp(s_m, S, p2[:, 1])], 1)
        p3 = np.concatenate([pm, np.zeros((N_MARKERS, 1))], 1) @ rot.T + origin
        p3 = p3 + rng.normal(0, 0.015, p3.shape)
        for k in range(N_MARKERS):
            rows["frame"].append(f"{fi:06d}")
            rows["t"].append(float(tc))
            rows["marker"].append(k + 1)
            rows["x"].append(float(p3[k, 0]))
            rows["y"].append(float(p3[k, 1]))
            rows["z"].append(float(p3[k, 2]))
            rows["status"].append("ok")
    pq.write_table(pa.table(rows), d / "markers.parquet")
    (d / "run.json").write_text(
        json.dumps({"run": name, "experiment": experiment, "split": split}, indent=1)
    )
    return len(t_cam)


def render(root: Path, seed: int, scale: float) -> None:
    rng = np.random.default_rng(seed)
    rig = draw_rig(rng)
    counts = {}
    for split, exps, dur in (("train", TRAIN, 140.0 * scale), ("test", TEST, 47.0 * scale)):
        seen: dict[str, int] = {}
        for e in exps:
            seen[e] = seen.get(e, 0) + 1
            name = f"{split}_{e}_{seen[e]:02d}"
            counts[name] = write_run(
                root, name, e, split, rig, np.random.default_rng([seed, len(counts)]), dur
            )
            print(f"  {name}: {counts[name]} frames", flush=True)
    (root / "rig.json").write_text(
        json.dumps({k: np.asarray(v).tolist() for k, v in rig.items()}, indent=1)
    )


def plain_recipe(data, seed: int = 0) -> np.ndarray:
    """The plain recipe (see the module docstring): MC-mean predictions of test+ood rows."""
    import torch

    torch.manual_seed(seed)
    torch.set_num_threads(1)
    tr = data.split == "train"
    X, Y = data.features, data.shapes.reshape(len(data.shapes), -1)
    lo, hi = X[tr].min(0), X[tr].max(0)
    mu, sd = Y[tr].mean(0), Y[tr].std(0) + 1e-9

    def xn(x):
        return torch.tensor((x - lo) / (hi - lo + 1e-12), dtype=torch.float32)

    net = torch.nn.Sequential(
        torch.nn.Linear(X.shape[1], 512), torch.nn.ReLU(), torch.nn.Dropout(0.3),
        torch.nn.Linear(512, 256), torch.nn.ReLU(), torch.nn.Dropout(0.3),
        torch.nn.Linear(256, Y.shape[1]),
    )  # fmt: skip
    rng = np.random.default_rng(seed)
    idx = rng.permutation(np.flatnonzero(tr))
    nv = len(idx) // 10
    va, fit = idx[:nv], idx[nv:]
    xf, yf = xn(X[fit]), torch.tensor((Y[fit] - mu) / sd, dtype=torch.float32)
    xv, yv = xn(X[va]), torch.tensor((Y[va] - mu) / sd, dtype=torch.float32)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    best, best_state, bad = np.inf, None, 0
    for _ in range(300):
        net.train()
        perm = torch.randperm(len(xf))
        for b in range(0, len(xf), 256):
            sel = perm[b : b + 256]
            opt.zero_grad()
            loss = torch.nn.functional.mse_loss(net(xf[sel]), yf[sel])
            loss.backward()
            opt.step()
        net.eval()
        with torch.no_grad():
            v = float(torch.nn.functional.mse_loss(net(xv), yv))
        if v < best - 1e-6:
            best, bad = v, 0
            best_state = {k: t.clone() for k, t in net.state_dict().items()}
        else:
            bad += 1
            if bad >= 10:
                break
    net.load_state_dict(best_state)
    net.train()  # MC dropout
    xt = xn(X)
    with torch.no_grad():
        pred = torch.stack([net(xt) for _ in range(100)]).mean(0).numpy()
    return pred * sd + mu


def score(root: Path, out: Path, train_overrides: dict | None = None) -> dict:
    from uncertainty_family import summarise

    from gtkit.dataset.builder import DatasetConfig, SplitConfig, build_dataset
    from gtkit.evaluation.metrics import evaluate
    from gtkit.formats.table import read_table
    from gtkit.shape.baselines import fit_table_baselines
    from gtkit.shape.network import train
    from gtkit.shape.recipes import TrainConfig

    out.mkdir(parents=True, exist_ok=True)
    table = out / "dataset.parquet"
    cfg = DatasetConfig(splits=SplitConfig(ood_experiments=OOD))
    build_dataset(root, table, config=cfg, progress=False)
    t0 = time.perf_counter()
    config = TrainConfig.from_dict(train_overrides or {}, source="--train")
    est = train(table, config, out=out / "model.pt", progress=False)
    train_s = time.perf_counter() - t0
    res_eval = evaluate(
        est, table, out / "eval", baselines=fit_table_baselines(table), progress=False
    )
    data = read_table(table)
    pred = plain_recipe(data).reshape(data.shapes.shape)
    res = {"train_s": train_s, "plain": {}}
    for exp in sorted(set(data.experiment[data.split != "train"])):
        m = (data.experiment == exp) & (data.split != "train")
        e = np.linalg.norm(pred[m] - data.shapes[m], axis=2)
        res["plain"][exp] = {
            "shape_median_mm": float(np.median(e)),
            "tip_median_mm": float(np.median(e[:, -1])),
        }
    res["gtkit"] = summarise(res_eval.metrics)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", choices=tuple(SEEDS), default="validation")
    ap.add_argument("--out", required=True)
    ap.add_argument(
        "--scale", type=float, default=1.0, help="run length factor (1: ~12.6 k train rows)"
    )
    ap.add_argument(
        "--train",
        default="",
        help="k=v,... TrainConfig overrides (a diagnostic: the defaults are what is reported)",
    )
    a = ap.parse_args()
    overrides: dict = {}
    for kv in filter(None, a.train.split(",")):
        k, v = kv.split("=", 1)
        try:
            overrides[k] = json.loads(v)
        except json.JSONDecodeError:
            overrides[k] = v
    root = Path(a.out) / "recording"
    if not (root / "rig.json").is_file():
        render(root, SEEDS[a.seed], a.scale)
    res = score(root, Path(a.out) / "results", overrides)
    (Path(a.out) / "blind.json").write_text(json.dumps(res, indent=1, default=str))
    print(json.dumps(res["plain"], indent=1))


if __name__ == "__main__":
    main()
