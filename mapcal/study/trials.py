"""One trial of the paper's simulation study: ``trial(spec) -> dict``, a pure function of its spec.

A trial builds its own generator from its key ``(seed, sweep_id, cell_id, repeat)`` (never a shared one, so
results do not depend on the executor or the number of workers), simulates one data set, runs the paper's
pipeline and mapcal's estimators on that same data, scores each against the truth, and adds the Cramér-Rao
bound as one more row (``method = "bound"``: the scores of X errors drawn from the bound's covariance, i.e. of
an efficient estimator on this very data). Truth is used for scoring only.

Sweeps (the paper, Zhang et al. 2018, Sec. 3.2 and 4.1; the choices where it is silent are stated in
docs/study/summary.md):

- ``fig7``: BXp, one point in the midplane of every pose, 3-D image rows with segmentation error (lateral,
  axial) and out-of-plane error (elevation) of the cell's SDs;
- ``fig8``: AX=XB with a linear array, the cell's phantom (points x scale), the first pose's first point found
  in the midplane, and either segmentation error (lateral, range) or the midplane search's out-of-plane error;
- ``table1``: the experiment's 125-pose grid and 5 virtual points, dual (bi-plane) and mono (linear) arrays,
  calibration from 4 points, internal and external precision (the paper's Table 1);
- ``acoustic``: as ``table1`` but every image measurement comes from synthesised channel data and mapcal's
  segmentation (envs/acoustics.py, mapcal/acoustics/segmentation/).

Segmentation errors are drawn N(0, s) (the paper's text) or U[0, s) (its authors' code), the cell's
``distribution``. U[0, s) has mean s/2: the joint ML is told it (its input has the known mean subtracted, its
noise model SD s/sqrt(12)); ``ml-misspecified`` is the ML on the raw data. The bound row is Gaussian only: with
uniform errors the support of the data depends on X, the Cramér-Rao regularity conditions fail, and an
estimator can beat the Gaussian bound of the same variance, so no bound row is given there.
``paper-code-truth`` (fig8 segmentation cells) is ``paper-code`` with its roll fit started at the true rolls, as
the authors' code starts it: evaluation code measuring what that start changes.

Accuracy and precision follow the paper's eq. 16-17 on the held-out poses' first point, reconstructed from its
error-free image position (as the authors' code does), so both measure X's error only; ``accuracy_abs_mm`` is
the authors' code's variant (mean of |error| per axis).
"""

from __future__ import annotations

import copy

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.calibration.crlb import cramer_rao_bound
from mapcal.calibration.estimators import bxp_point, calibrate
from mapcal.calibration.geometry import apply, make_transform, transform_error
from mapcal.calibration.metrics import accuracy, point_precision, precision, reconstruct_in_base
from mapcal.calibration.observations import Observations
from mapcal.calibration.paper_code import paper_code
from mapcal.calibration.synthetic import grid_rotations, phantom_offsets_mm, random_image_to_tcp, simulate
from mapcal.config import CalibrationConfig, NoiseModel, StudyConfig
from mapcal.errors import Unobservable

SWEEPS = ("fig7", "fig8", "table1", "acoustic", "budget")  # sweep_id = index (budget: mapcal.study.budget)
FIG7_METHODS = ("bxp", "ml")
FIG8_METHODS = ("paper", "paper-code", "tsai", "base-aligned")  # then ml (and ml-misspecified), below
TABLE1_METHODS = ("paper", "paper-code", "tsai", "base-aligned", "ml")
DISTRIBUTIONS = ("normal", "uniform")
METRICS = ("accuracy_mm", "accuracy_abs_mm", "precision_mm", "rotation_error_deg", "translation_error_mm",
           "internal_precision_mm", "external_precision_mm")


# ------------------------------------------------------------------------------------------ randomness
def trial_rngs(spec: dict) -> tuple[np.random.Generator, np.random.Generator]:
    """Two independent generators (data, bound draws) from the trial's key alone."""
    key = [int(spec["seed"]), SWEEPS.index(spec["study"]), int(spec["cell_id"]), int(spec["repeat"])]
    data, bound = np.random.SeedSequence(key).spawn(2)
    return np.random.default_rng(data), np.random.default_rng(bound)


def _truth_noise(midplane_mm: float) -> NoiseModel:
    """Truth-side noise for ``simulate``: only the midplane search's error (SD may be 0, an error-free cell, which
    NoiseModel's validation refuses because an estimator's weight must be finite); the study adds the
    segmentation errors itself (``_segmentation_error``)."""
    return NoiseModel.model_construct(lateral_mm=0.0, axial_mm=0.0, elevation_mm=0.0, range_mm=0.0,
                                      midplane_mm=float(midplane_mm))


def _segmentation_error(rng, sd_mm: float, shape, distribution: str) -> np.ndarray:
    """Segmentation errors (mm): N(0, sd) as the paper states, or U[0, sd) as its authors' code draws."""
    if distribution == "uniform":
        return sd_mm * rng.random(shape)
    return rng.normal(scale=sd_mm, size=shape)


def _model_sd(sd_mm: float, distribution: str, floor_mm: float) -> float:
    """The SD an estimator's noise model (and the bound) uses for an error of magnitude ``sd_mm``."""
    return max(sd_mm / np.sqrt(12.0) if distribution == "uniform" else sd_mm, floor_mm)


def _error_mean(sd_mm: float, distribution: str) -> float:
    """The mean (mm) of a segmentation error of magnitude ``sd_mm``: s/2 for U[0, s), else 0."""
    return sd_mm / 2 if distribution == "uniform" else 0.0


def _ml_rows(obs_cal, obs_cal_ml, ccfg, score, mean_mm: float) -> list[dict]:
    """The joint ML on the data with the known error mean removed, and (where the mean is not 0) on the raw
    data (``ml-misspecified``)."""
    rows = [_attempt("ml", lambda: calibrate(obs_cal_ml, ccfg, "ml").image_to_tcp, score)]
    if mean_mm:
        rows.append(_attempt("ml-misspecified", lambda: calibrate(obs_cal, ccfg, "ml").image_to_tcp, score))
    return rows


def true_rolls(truth_x: np.ndarray, element_mm: np.ndarray):
    """``roll_start`` for ``paper_code`` (evaluation only): the roll about image x that takes each group's
    partial pose to its true pose ``T(-c) T_base_tcp X``."""
    def start(groups, partial):
        true = groups.tcp_to_base @ truth_x
        true[:, :3, 3] -= element_mm
        rel = np.swapaxes(partial[:, :3, :3], 1, 2) @ true[:, :3, :3]
        return Rotation.from_matrix(rel).as_rotvec()[:, 0]
    return start


# --------------------------------------------------------------------------------------- the paper's set-up
def phantom_model_mm(n_points: int, scale: float, spacing_mm: float) -> np.ndarray:
    """The authors' phantom (funPhantomModel.m): layers 0, s, 2s, ... of the square {0, s}^2, 4 points a layer,
    times ``scale``; (n_points, 3), mm, row 0 at the origin. Four points are planar (the paper's base design)."""
    square = np.array([[0, 0], [1, 1], [0, 1], [1, 0]], dtype=float)
    layers = [np.column_stack([square, np.full(4, k)]) for k in range(n_points // 4)]
    return np.vstack(layers) * spacing_mm * scale


def paper_data(cfg: StudyConfig, image_to_tcp: np.ndarray, model_mm: np.ndarray, rng, *, array: str,
               midplane_mm: float = 0.0):
    """Simulate the authors' pose generator: at pose g the phantom's orientation in the image is E_g (XYZ Euler
    angles ~ N(0, rotation_sd_deg)) and its point 0 lies in the image midplane at a uniform lateral position and
    depth; the virtual phantom is made of the Base translations ``-model_mm``. Returns (obs, truth) noise-free
    but for the midplane search error of pose 0's point 0 (linear array)."""
    euler = rng.normal(scale=cfg.rotation_sd_deg, size=(cfg.n_poses, 3))
    phantom_in_image = Rotation.from_euler("XYZ", euler, degrees=True)
    # image orientation in Base = E^-1, so the TCP orientation is E^-1 R_X^-1
    tcp = phantom_in_image.inv() * Rotation.from_matrix(image_to_tcp[:3, :3]).inv()
    (l0, l1), (d0, d1) = cfg.lateral_range_mm, cfg.depth_range_mm
    return simulate(image_to_tcp, tcp, -model_mm, rng, noise=_truth_noise(midplane_mm), array=array,
                    target_image_mm=((l0 + l1) / 2, (d0 + d1) / 2, 0.0), target_spread_mm=((l1 - l0) / 2, (d1 - d0) / 2, 0.0),
                    reference_rotation=Rotation.identity(), midplane=(0, 0))


def split_poses(rng, n_poses: int, n_calibration: int, n_evaluation: int, keep: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The paper's split: ``n_calibration`` random poses (always ``keep``, the midplane pose) and
    ``n_evaluation`` random others."""
    rest = rng.permutation(np.delete(np.arange(n_poses), keep))
    cal = np.concatenate([[keep], rest[: n_calibration - 1]])
    return np.sort(cal), np.sort(rest[n_calibration - 1: n_calibration - 1 + n_evaluation])


# ----------------------------------------------------------------------------------------------- scoring
class Scorer:
    """Scores an estimate of X (4x4, mm) against the truth: eq. 16-17 on error-free evaluation points (Base, mm),
    X's rotation/translation error, and optionally Table 1's internal/external precision on measured rows."""

    def __init__(self, truth_x, element_mm, eval_tcp_to_base=None, eval_image_mm=None, internal=None, external=None):
        self.truth_x, self.c = truth_x, np.asarray(element_mm, float)
        self.b, self.p = eval_tcp_to_base, eval_image_mm
        self.internal, self.external = internal, external  # Observations with measured 3-D rows, or None

    def __call__(self, x: np.ndarray, internal: Observations | None = None) -> dict:
        if not np.all(np.isfinite(x)):
            raise ValueError("non-finite estimate")
        rot, t = transform_error(x, self.truth_x)
        out = {"rotation_error_deg": rot, "translation_error_mm": t}
        if self.b is not None:
            pts = apply(self.b @ x, self.p)
            out.update(accuracy_mm=accuracy(pts, self.c), precision_mm=precision(pts),
                       accuracy_abs_mm=float(np.linalg.norm(np.abs(pts - self.c).mean(axis=0))))
        internal = internal if internal is not None else self.internal
        if internal is not None:
            out["internal_precision_mm"] = float(np.mean(list(point_precision(internal, x).values())))
        if self.external is not None:
            out["external_precision_mm"] = precision(reconstruct_in_base(self.external, x))
        return out

    def many(self, xs: np.ndarray) -> dict[str, np.ndarray]:
        """The eq. 16-17 and X-error scores of a stack of estimates ``(D, 4, 4)``, each ``(D,)`` (vectorised
        ``__call__`` without the Table 1 precisions; the evaluation points are error-free, so all finite)."""
        rel = np.swapaxes(self.truth_x[:3, :3], 0, 1) @ xs[:, :3, :3]
        out = {"rotation_error_deg": np.degrees(Rotation.from_matrix(rel).magnitude()),
               "translation_error_mm": np.linalg.norm(xs[:, :3, 3] - self.truth_x[:3, 3], axis=1)}
        if self.b is not None:
            pts = apply(self.b[None] @ xs[:, None], self.p[None])  # (D, N, 3)
            err = pts - self.c
            out.update(accuracy_mm=np.linalg.norm(err.mean(axis=1), axis=1),
                       precision_mm=np.linalg.norm(np.sqrt(((pts - pts.mean(axis=1, keepdims=True)) ** 2).mean(axis=1)), axis=1),
                       accuracy_abs_mm=np.linalg.norm(np.abs(err).mean(axis=1), axis=1))
        return out


def bound_scores(obs_cal: Observations, noise: NoiseModel, score: Scorer, rng, draws: int) -> dict:
    """The Cramér-Rao bound on X for the calibration rows, as the mean scores of ``draws`` X errors drawn from
    its covariance (rotation vector, rad, TCP frame, left perturbation; translation, mm)."""
    cov = cramer_rao_bound(obs_cal, noise, score.truth_x, score.c).covariance
    w, v = np.linalg.eigh(cov)
    delta = rng.standard_normal((draws, 6)) @ (v * np.sqrt(np.clip(w, 0, None))).T
    rot = Rotation.from_rotvec(delta[:, :3]).as_matrix() @ score.truth_x[:3, :3]
    xs = make_transform(rot, score.truth_x[:3, 3] + delta[:, 3:])
    if score.internal is None and score.external is None:
        return {k: float(np.mean(v)) for k, v in score.many(xs).items()}
    rows = [score(x) for x in xs]
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def calibration_config(cfg: StudyConfig, noise: NoiseModel) -> CalibrationConfig:
    """The estimators' configuration in a trial: its noise model and the study's observability gate."""
    return CalibrationConfig(noise=noise, max_sd_rotation_deg=cfg.max_sd_rotation_deg,
                             max_sd_translation_mm=cfg.max_sd_translation_mm)


def _attempt(method: str, fn, score, **score_kw) -> dict:
    """Run one estimator; a failure is a row with ``ok = 0`` and the error's first line, an observability refusal
    (Unobservable) one with ``ok = 0`` and "no result: <reason>"."""
    try:
        return {"method": method, "ok": 1, "error": "", **score(fn(), **score_kw)}
    except Unobservable as exc:
        return {"method": method, "ok": 0, "error": f"no result: {str(exc).splitlines()[0][:240]}"}
    except Exception as exc:  # an estimator that fails on a draw is reported, not hidden
        return {"method": method, "ok": 0, "error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:160]}"}


def _bound_row(obs_cal, noise, score, rng, draws) -> dict:
    return _attempt("bound", lambda: None, lambda _: bound_scores(obs_cal, noise, score, rng, draws))


# ------------------------------------------------------------------------------------------------ sweeps
def _fig7(spec: dict, cfg: StudyConfig) -> list[dict]:
    """BXp (paper Fig. 7): one point, in the midplane at every pose; lateral and axial get segmentation error,
    elevation the out-of-plane error (the paper's additive error model)."""
    rng, bound_rng = trial_rngs(spec)
    seg, oop, dist = float(spec["seg_mm"]), float(spec["oop_mm"]), spec.get("distribution", "normal")
    x_true = random_image_to_tcp(rng)
    obs0, truth = paper_data(cfg, x_true, np.zeros((1, 3)), rng, array="biplane")
    err = _segmentation_error(rng, seg, (len(obs0), 2), dist)
    oop_err = rng.normal(scale=oop, size=len(obs0))

    def measured(mean_mm):
        image = obs0.image_mm.copy()
        image[:, :2] += err - mean_mm
        image[:, 2] += oop_err
        return Observations.build(obs0.pose, obs0.point, obs0.tcp_pose, image, midplane=obs0.midplane)

    mean = _error_mean(seg, dist)
    obs, obs_ml = measured(0.0), measured(mean)
    cal, ev = split_poses(rng, cfg.n_poses, cfg.n_calibration, cfg.n_evaluation)
    s = _model_sd(seg, dist, cfg.noise_floor_mm)
    noise = NoiseModel(lateral_mm=s, axial_mm=s, range_mm=s, elevation_mm=max(oop, cfg.noise_floor_mm),
                       midplane_mm=max(oop, cfg.noise_floor_mm))
    ccfg = calibration_config(cfg, noise)
    obs_cal, obs_cal_ml = obs.select_poses(cal), obs_ml.select_poses(cal)
    m = np.isin(obs.pose, ev)
    score = Scorer(x_true, truth.element_in_base_mm, obs.tcp_to_base_mm[m], truth.image_mm[m])
    rows = [_attempt("bxp", lambda: bxp_point(obs_cal, ccfg, 0).image_to_tcp, score),
            *_ml_rows(obs_cal, obs_cal_ml, ccfg, score, mean)]
    return rows + ([_bound_row(obs_cal, noise, score, bound_rng, cfg.bound_draws)] if dist == "normal" else [])


def _fig8(spec: dict, cfg: StudyConfig) -> list[dict]:
    """AX=XB with a linear array (paper Fig. 8): lateral and range get segmentation error; pose 0's point 0 is
    placed by a midplane search off by the out-of-plane error and reported with elevation 0."""
    rng, bound_rng = trial_rngs(spec)
    seg, oop, dist = float(spec["seg_mm"]), float(spec["oop_mm"]), spec.get("distribution", "normal")
    x_true = random_image_to_tcp(rng)
    model = phantom_model_mm(int(spec["n_points"]), float(spec["scale"]), cfg.spacing_mm)
    obs0, truth = paper_data(cfg, x_true, model, rng, array="linear", midplane_mm=oop)
    err = _segmentation_error(rng, seg, (len(obs0), 2), dist)
    mid = obs0.midplane

    def measured(mean_mm):
        image, rng_mm = obs0.image_mm.copy(), obs0.range_mm + err[:, 1] - mean_mm
        image[:, 0] += err[:, 0] - mean_mm
        image[mid, 1] = rng_mm[mid]  # a midplane row reports axial = range, elevation 0
        return Observations.build(obs0.pose, obs0.point, obs0.tcp_pose, image, rng_mm, mid)

    mean = _error_mean(seg, dist)
    obs, obs_ml = measured(0.0), measured(mean)
    cal, ev = split_poses(rng, cfg.n_poses, cfg.n_calibration, cfg.n_evaluation)
    s = _model_sd(seg, dist, cfg.noise_floor_mm)
    noise = NoiseModel(lateral_mm=s, axial_mm=s, elevation_mm=s, range_mm=s, midplane_mm=max(oop, cfg.noise_floor_mm))
    ccfg = calibration_config(cfg, noise)
    obs_cal, obs_cal_ml = obs.select_poses(cal), obs_ml.select_poses(cal)
    m = np.isin(obs.pose, ev) & (obs.point == 0)
    score = Scorer(x_true, truth.element_in_base_mm, obs.tcp_to_base_mm[m], truth.image_mm[m])
    rows = [_attempt(name, lambda name=name: calibrate(obs_cal, ccfg, name).image_to_tcp, score) for name in FIG8_METHODS]
    if seg > 0:  # evaluation only: the authors' start at the true rolls
        start = true_rolls(x_true, truth.element_in_base_mm)
        rows.append(_attempt("paper-code-truth", lambda: paper_code(obs_cal, ccfg, start).image_to_tcp, score))
    rows += _ml_rows(obs_cal, obs_cal_ml, ccfg, score, mean)
    return rows + ([_bound_row(obs_cal, noise, score, bound_rng, cfg.bound_draws)] if dist == "normal" else [])


def _table1_data(cfg: StudyConfig, rng, noise: NoiseModel):
    """The experiment's set-up: steps^3 grid poses, 5 virtual points (tetrahedron), random X; dual (bi-plane)
    and mono (linear) data on the same poses (the same geometry draws; independent noise)."""
    x_true = random_image_to_tcp(rng)
    rots = grid_rotations(cfg.table1_step_deg, cfg.table1_steps)
    offsets = phantom_offsets_mm(5, cfg.table1_spacing_mm, "tetrahedron")
    geometry = copy.deepcopy(rng)  # both arrays see the same poses
    dual, truth = simulate(x_true, rots, offsets, rng, noise=noise, array="biplane")
    mono, _ = simulate(x_true, rots, offsets, geometry, noise=noise, array="linear")
    return x_true, truth, dual, mono


def _table1(spec: dict, cfg: StudyConfig) -> list[dict]:
    """Table 1 analogue: calibrate from points 0-3 of every pose, internal precision on those points' measured
    3-D (bi-plane) rows, external precision on point 4's; the mono-array calibration is scored on the dual
    array's 3-D rows of the same trial, as the paper scored it on the bi-plane positions."""
    rng, bound_rng = trial_rngs(spec)
    sd = cfg.table1_noise_mm
    noise = NoiseModel(lateral_mm=sd, axial_mm=sd, elevation_mm=sd, range_mm=sd, midplane_mm=cfg.table1_midplane_mm)
    ccfg = calibration_config(cfg, noise)
    x_true, truth, dual, mono = _table1_data(cfg, rng, noise)
    calib = dual.point < 4
    score = Scorer(x_true, truth.element_in_base_mm, internal=dual.subset(calib), external=dual.subset(~calib))
    rows = []
    for array, obs in (("biplane", dual), ("linear", mono)):
        obs_cal = obs.subset(obs.point < 4)
        out = [_attempt(name, lambda name=name: calibrate(obs_cal, ccfg, name).image_to_tcp, score) for name in TABLE1_METHODS]
        if array == "biplane":
            for k in range(4):
                out.append(_attempt(f"bxp[{k}]", lambda k=k: bxp_point(obs_cal, ccfg, k).image_to_tcp, score,
                                    internal=dual.subset(dual.point == k)))
        out.append(_bound_row(obs_cal, noise, score, bound_rng, cfg.bound_draws))
        rows += [{"array": array, **r} for r in out]
    return rows
