"""Typed configuration: the one source of truth for every parameter, loaded from TOML and validated.

Every section is a pydantic model with ``extra="forbid"``, so an unknown key is an error, and each field states
its unit in its name or description and its allowed range in its constraints. ``load_config`` turns any
validation problem into a one-line :class:`mapcal.errors.InputError` that names the key and the allowed range.
"""

from __future__ import annotations

import math
import re
import sys
import typing
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from mapcal.errors import InputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def _is_tuple(annotation) -> bool:
    """True for ``tuple[...]`` and ``tuple[...] | None``."""
    if typing.get_origin(annotation) is tuple:
        return True
    return any(typing.get_origin(a) is tuple for a in typing.get_args(annotation))


class Section(BaseModel):
    """Every config section: unknown keys refused, strict types (``snr_db = "20"`` or ``steps = 3.0`` is an error,
    not coerced) and every float finite (NaN and infinity refused in every field, lists and tuples included)."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, strict=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _lists_to_tuples(cls, data):
        """TOML and JSON have arrays only: a list is accepted where the field is a tuple (strict mode would not)."""
        if isinstance(data, dict):
            fixed = {k: tuple(v) for k, v in data.items()
                     if isinstance(v, list) and k in cls.model_fields and _is_tuple(cls.model_fields[k].annotation)}
            if fixed:
                data = {**data, **fixed}
        return data


def _check_min_max(section: str, key: str, value: tuple[float, float], *, lower: float | None = None) -> None:
    """A (min, max) pair: min <= max, and min >= ``lower`` when given."""
    lo, hi = value
    if not lo <= hi:
        raise ValueError(f"{section}.{key} must be (min, max) with min <= max, got ({lo:g}, {hi:g})")
    if lower is not None and lo < lower:
        raise ValueError(f"{section}.{key} must be >= {lower:g}, got ({lo:g}, {hi:g})")


# --------------------------------------------------------------------------------------------- calibration
class NoiseModel(Section):
    """Standard deviations of the image measurements (mm), used as weights by the joint ML fit and by the
    Cramér-Rao bound."""

    lateral_mm: float = Field(0.5, gt=0, le=20)
    axial_mm: float = Field(0.5, gt=0, le=20)
    elevation_mm: float = Field(0.5, gt=0, le=20, description="bi-plane elevation (from the second array)")
    range_mm: float = Field(0.5, gt=0, le=20, description="linear-array range sqrt(y^2+z^2)")
    midplane_mm: float = Field(0.3, gt=0, le=20, description="elevation of a midplane row (midplane search)")
    range_scale_sd: float = Field(0.0, ge=0, le=0.1, description="relative SD of every range and axial "
                                  "measurement's scale (the speed of sound the pipeline assumes: water changes by 0.21 "
                                  "%/°C near 20 °C); not estimated, but X's covariance includes what it causes")
    range_offset_sd_mm: float = Field(0.0, ge=0, le=20, description="prior SD of an unknown common offset of every "
                                      "range and axial measurement (a system delay the pipeline does not know: 1.48 mm "
                                      "per us in water), used where the calibration does not estimate that offset "
                                      "(calibration.nuisance): X's covariance then includes what it causes")
    kinematic_dh_sd_m: float = Field(0.0, ge=0, le=0.01, description="prior SD of the arm's unknown DH length errors "
                                     "(a and d of every joint; the residual of the factory kinematic calibration, fixed "
                                     "for the arm: UR and the literature put a factory-calibrated arm's absolute "
                                     "accuracy at a few tenths of a mm, docs/simulation.md \"Error sources\"); X's "
                                     "covariance includes what it causes where the table has the joint readings")
    kinematic_dh_sd_rad: float = Field(0.0, ge=0, le=0.01, description="the same for the DH angles (the joint zero "
                                       "offsets and the twists alpha)")
    channel_delay_sd_mm: float = Field(0.003, ge=0, le=1, description="SD of each receive channel's own delay, as "
                                       "a path length (1.48 um per ns; a scanner's channels match to 1-2 ns): the "
                                       "wavefront offsets' floor, the same pattern in every acquisition "
                                       "(docs/estimators.md \"Nuisance parameters\")")
    biplane_roll_sd_deg: float = Field(0.0, ge=0, le=5, description="prior SD of an unknown common rotation of every "
                                       "bi-plane (3-D) position about the image lateral axis: the second array's "
                                       "placement in the probe head (a roll of the convex array about its centre by d "
                                       "turns the positions by 1.2-1.6 d over 15-55 mm depth, a shift t of it along "
                                       "elevation by 0.7-0.9 t / depth; docs/estimators.md \"The probe's "
                                       "second array\"); X's covariance includes what it causes")


Nuisance = Literal["auto", "estimate", "fixed"]


class NuisanceConfig(Section):
    """ml: parameters besides X and the element that the joint fit may estimate (docs/estimators.md "Nuisance
    parameters"). ``auto``: estimated when the data determine it (its information is not rank-deficient, its
    correlation with every other parameter is at most ``max_correlation`` and X with it free still passes the
    observability gate), else fixed at 0 with its prior SD (calibration.noise) as a consider term; ``estimate``:
    always estimated; ``fixed``: never. The calibration file records each one's value, SD, and why."""

    range_offset: Nuisance = Field("auto", description="range offsets (mm): one common to every range and axial "
                                   "measurement (a system delay: electronics, the lens; from image positions alone "
                                   "confounded with X's translation along the image axial axis; the run's wavefront "
                                   "offsets determine it, so auto estimates it where noise.range_offset_sd_mm says it "
                                   "is unknown) and the linear array's beyond the bi-plane rows' (determined when the "
                                   "table has both kinds of rows)")
    range_scale: Nuisance = Field("auto", description="a common relative scale of those measurements (the speed of "
                                  "sound the pipeline assumes)")
    max_correlation: float = Field(0.99, gt=0, lt=1, description="auto: largest |correlation| of a nuisance with any "
                                   "other parameter for it to be estimated")


class CalibrationConfig(Section):
    method: str = Field("ml", description="estimator name; see `mapcal calibrate --help`")
    noise: NoiseModel = NoiseModel()
    nuisance: NuisanceConfig = NuisanceConfig()
    robust_loss: Literal["linear", "soft_l1", "huber", "cauchy"] = "linear"
    wavefront: bool = Field(True, description="ml: the rows' wavefront offsets (the arrival's curvature across each "
                            "array, which needs no time origin) measure the range offsets, so that an unknown system "
                            "delay is estimated where calibration.nuisance lets it be (docs/estimators.md \"Nuisance "
                            "parameters\")")
    group_inflation: bool = Field(True, description="ml: inflate X's covariance wherever the residuals scatter more "
                                  "between pose groups than independent rows predict (an error the acquisitions of "
                                  "one probe orientation share; docs/estimators.md \"Errors a pose group shares\")")
    robust_scale: float = Field(3.0, gt=0, le=100, description="residual (in sigmas) where the robust loss bends")
    pure_translation_tol_deg: float = Field(0.1, gt=0, le=5)
    holdout_fraction: float = Field(0.5, gt=0, lt=1, description="share of pose groups held out for evaluation")
    max_sd_rotation_deg: float = Field(1.0, gt=0, le=180, description="an estimator whose predicted SD of X's "
                                       "rotation (worst axis) is above this returns no X but the reason")
    max_sd_translation_mm: float = Field(1.0, gt=0, le=1000, description="the same limit for X's translation "
                                         "(worst direction)")
    reject_outliers: bool = Field(True, description="ml: exclude acquisitions whose localisation is inconsistent "
                                  "with the rest (gross errors, e.g. an echo picked) before the final fit and its "
                                  "covariance (mapcal.calibration.outliers)")
    outlier_alpha: float = Field(1e-4, gt=0, le=0.1, description="size of that test: the chance that a good "
                                 "acquisition is excluded (chi-square quantile 1 - alpha of its residual in the "
                                 "data's robust scatter)")


# -------------------------------------------------------------------------------------------- acoustics

Vec3 = tuple[float, float, float]


class _ArraySection(Section):
    @model_validator(mode="after")
    def _width_within_pitch(self):
        if self.element_width_mm > self.pitch_mm:
            raise ValueError(f"element_width_mm ({self.element_width_mm}) must be <= pitch_mm ({self.pitch_mm})")
        return self


class LinearArrayConfig(_ArraySection):
    """The bi-plane probe's linear (sagittal) array. Element k sits at x = (k - (n-1)/2)·pitch, y = z = 0 in the
    image frame, facing +y; its elevation (lens) direction is +z."""

    n_elements: int = Field(128, ge=2, le=1024)
    pitch_mm: float = Field(0.3, gt=0, le=5)
    element_width_mm: float = Field(0.27, gt=0, le=5, description="lateral width of one element (<= pitch)")
    elevation_height_mm: float = Field(4.0, gt=0, le=30, description="lens aperture height h along elevation")
    elevation_focus_mm: float = Field(25.0, gt=0, le=500, description="lens (elevation) focal distance F")


class ConvexArrayConfig(_ArraySection):
    """The bi-plane probe's convex (transverse) array. Canonical layout: elements on an arc of radius R about an
    axis along image x through ``centre_mm``; element k at angle phi_k = (k - (n-1)/2)·pitch/R from +y towards
    +z, position centre + R·(0, cos phi, sin phi), facing outwards; imaging plane is the y–z plane, elevation
    (lens) direction along the axis. ``rotation_deg`` (a rotation vector, degrees) turns that layout about
    ``centre_mm``. The default puts the apex 2 mm behind the linear array's face at x = 0 so that both arrays
    see the same points; a real probe has the transverse array nearer the tip: set centre_mm[0]."""

    n_elements: int = Field(128, ge=2, le=1024)
    pitch_mm: float = Field(0.2, gt=0, le=5, description="arc length between element centres")
    element_width_mm: float = Field(0.18, gt=0, le=5)
    radius_mm: float = Field(10.0, gt=0, le=200)
    elevation_height_mm: float = Field(4.0, gt=0, le=30)
    elevation_focus_mm: float = Field(25.0, gt=0, le=500)
    centre_mm: Vec3 = Field((0.0, -12.0, 0.0), description="centre of curvature in the image frame (mm)")
    rotation_deg: Vec3 = Field((0.0, 0.0, 0.0), description="rotation vector (deg) of the layout about centre_mm")


class ProbeConfig(Section):
    linear: LinearArrayConfig = LinearArrayConfig()
    convex: ConvexArrayConfig = ConvexArrayConfig()
    biplane: bool = Field(True, description="synthesise/expect the convex array's channel data (rf2) too")


class SourceConfig(Section):
    """The active element: a PZT disc (baffled piston) driven with a Gaussian-modulated pulse."""

    radius_mm: float = Field(0.5, gt=0, le=10, description="disc radius a (1 mm disc: 0.5)")
    f0_hz: float = Field(10e6, gt=1e5, le=100e6, description="pulse centre frequency")
    fractional_bandwidth: float = Field(0.6, gt=0.05, le=2.0, description="-6 dB amplitude-spectrum width / f0")
    directivity: bool = Field(True, description="apply the disc's piston directivity 2·J1(ka·sinθ)/(ka·sinθ)")


class MediumConfig(Section):
    """The propagation medium. Attenuation alpha(f) = attenuation_db_cm_mhz · f_MHz**attenuation_power dB/cm;
    None picks the kind's default (water 0.0022 dB/cm/MHz², tissue 0.5 dB/cm/MHz)."""

    kind: Literal["water", "tissue"] = "water"
    temperature_c: float = Field(20.0, ge=0, le=95, description="water temperature (Marczak 1997 polynomial range)")
    speed_of_sound_m_s: float | None = Field(None, ge=1000, le=2000, description="override of the kind's speed")
    attenuation_db_cm_mhz: float | None = Field(None, ge=0, le=10, description="dB/(cm·MHz^power)")
    attenuation_power: float | None = Field(None, ge=0, le=3, description="frequency exponent (water 2, tissue 1)")


class AcquisitionConfig(Section):
    """Channel-data acquisition. SNR: with the source at (0, snr_reference_depth_mm, 0) facing the probe, the
    noise-free peak amplitude of the strongest linear-array channel divided by the standard deviation of the
    additive white Gaussian noise per sample (full band, 0..fs/2), in dB (20·log10). The noise level is then
    fixed for every acquisition and both arrays; other source positions have other SNRs. That reference peak
    maps to ``full_scale_headroom_db`` below int16 full scale (32767); larger samples clip."""

    fs_hz: float = Field(40e6, gt=1e6, le=500e6)
    n_samples: int = Field(2048, ge=16, le=65536)
    trigger_delay_s: float = Field(0.0, ge=-1e-3, le=1e-3, description="time of sample 0 after the source fired")
    snr_db: float | None = Field(20.0, ge=-20, le=120, description="see class doc; None: no noise")
    snr_reference_depth_mm: float = Field(30.0, gt=0, le=500)
    full_scale_headroom_db: float = Field(20.0, ge=0, le=80)
    fast_noise: bool = Field(True, description="16-bit inverse-CDF Gaussian noise (|x| <= 4.3 sigma), ~2x faster; "
                             "False: numpy's exact normal sampler")


VIEWER_PORT = 9876  # the rerun viewer's gRPC port (its own default)
DEFAULT_VIEWER = f"127.0.0.1:{VIEWER_PORT}"
_HOST = r"(?P<host>[^/:\s]+|\[[0-9a-fA-F:]+\])"


def grpc_url(address: str) -> str:
    """A viewer's gRPC URL from ``HOST:PORT``, ``PORT`` (on 127.0.0.1) or a ``rerun[+http|+https]://HOST:PORT/proxy``
    URL; ValueError (one line) otherwise."""
    text = str(address).strip()
    m = (re.fullmatch(rf"rerun(?:\+https?)?://{_HOST}:(?P<port>\d{{1,5}})/proxy", text)
         or re.fullmatch(rf"(?:{_HOST}:)?(?P<port>\d{{1,5}})", text))
    if m is None or not 0 < int(m["port"]) < 65536:
        raise ValueError(f"{address!r} is not a viewer address; give HOST:PORT (e.g. {DEFAULT_VIEWER}) or "
                         "rerun+http://HOST:PORT/proxy")
    return text if text.startswith("rerun") else f"rerun+http://{m['host'] or '127.0.0.1'}:{m['port']}/proxy"



# ----------------------------------------------------------------------------------- protocol, simulation
class AcousticsConfig(Section):
    """Channel-data artefacts of a real rig, added by the simulator (envs/artefacts.py, docs/acoustics.md
    "Artefacts"). Every one is off here (the clean one-way model); configs/sim.toml switches the realistic ones on."""

    impulse: Literal["gaussian", "pzt", "file"] = Field(
        "gaussian", description="element impulse response: the Gaussian pulse, an under-damped PZT (the Gaussian "
        "drive filtered by a resonance at source.f0_hz with ring_time_s), or a measured pulse (pulse_file)")
    ring_time_s: float = Field(0.1e-6, gt=0, le=5e-6, description="PZT resonance: 1/e amplitude decay time (s)")
    pulse_file: str | None = Field(None, description="NPZ with 'pulse' (sampled at acquisition.fs_hz) and "
                                   "'arrival_index' (sample of the arrival instant, the onset)")
    reverberation: bool = Field(False, description="probe face <-> element reverberation: copies at 3x, 5x range")
    reverberation_gain: float = Field(0.3, ge=0, le=2, description="amplitude of the 3x copy over the direct wave "
                                      "(the 5x copy: its square)")
    element_echo_delay_s: float = Field(0.0, ge=0, le=20e-6, description="a copy of the direct wave this much later "
                                        "(the element's own backing/matching-layer reverberation), same moveout; 0: none")
    element_echo_gain: float = Field(0.5, ge=0, le=4, description="amplitude of that copy over the direct wave")
    image_sources: bool = Field(False, description="reflections off the post, tank floor and walls (image sources)")
    post_offset_mm: float = Field(3.0, gt=0, le=50, description="post face behind the disc (the post echo's image "
                                  "source lies 2x this behind the element, along its axis)")
    post_gain: float = Field(0.5, ge=0, le=2, description="post echo amplitude over the direct wave")
    wall_gain: float = Field(0.3, ge=0, le=2, description="floor/wall echo amplitude (reflection coefficient)")
    wall_distance_mm: tuple[float, float] = Field(
        (4.0, 20.0), description="distance (min, max) of the floor/wall planes beyond the element, mm, drawn per "
        "acquisition (in the simulated rig too: they stand in for clutter nearer than the tank's real walls)")
    shadow_tilt_deg: float = Field(0.0, ge=0, le=90, description="the direct path is partly shadowed by the holder's "
                                   "rim (x shadow_gain) on every ray that leaves the disc more than this off its axis "
                                   "(element tilted away from that part of the array), so the post echo can be the "
                                   "strongest arrival; 0: never")
    shadow_gain: float = Field(0.5, ge=0, le=1, description="direct-path amplitude factor when shadowed")
    feedthrough_counts: float = Field(0.0, ge=0, le=32767, description="pulser feed-through burst at the trigger "
                                      "(t = 0 after firing) on every channel, peak counts; 0: none")
    feedthrough_ring_s: float = Field(0.3e-6, gt=0, le=10e-6, description="feed-through decay time (s)")
    gain_spread_db: float = Field(0.0, ge=0, le=10, description="SD of the per-channel gain (dB)")
    delay_spread_s: float = Field(0.0, ge=0, le=100e-9, description="SD of the per-channel delay (s)")
    dead_elements: int = Field(0, ge=0, le=64, description="channels with no signal (per array)")
    weak_elements: int = Field(0, ge=0, le=64, description="channels weakened by weak_db (per array)")
    weak_db: float = Field(12.0, ge=0, le=60, description="attenuation of a weak channel (dB)")
    dc_offset_counts: float = Field(0.0, ge=0, le=5000, description="SD of the per-channel DC offset (counts)")
    channel_seed: int = Field(1, ge=0, description="seed of the probe's fixed channel properties (gains, delays, "
                              "dead and weak elements, offsets)")

    @model_validator(mode="after")
    def _check(self):
        _check_min_max("acoustics", "wall_distance_mm", self.wall_distance_mm, lower=0.1)
        if self.impulse == "file" and not self.pulse_file:
            raise ValueError("acoustics.impulse = 'file' needs acoustics.pulse_file")
        return self

    @property
    def any(self) -> bool:
        """True when some artefact is on."""
        return (self.impulse != "gaussian" or self.reverberation or self.element_echo_delay_s > 0 or self.image_sources or self.shadow_tilt_deg > 0
                or self.feedthrough_counts > 0 or self.gain_spread_db > 0 or self.delay_spread_s > 0
                or self.dead_elements > 0 or self.weak_elements > 0 or self.dc_offset_counts > 0)


class ProtocolConfig(Section):
    """The pose plan. ``mode = "grid"``: the paper's fixed plan, ``steps**3`` orientations (rotations about x, y, z of
    the reference frame in ``step_deg`` steps) and at each a virtual phantom of ``n_points`` pure Base-frame robot
    translations (see mapcal.protocol.plan). ``mode = "adaptive"`` (default): the closed loop of
    mapcal.protocol.adaptive, which refits X after every group and chooses the next by information per second."""

    mode: Literal["adaptive", "grid"] = Field(
        "adaptive", description="adaptive: the closed-loop protocol (X refitted after every group, the next group "
        "chosen by information per second, stopped at the target SD); grid: the paper's fixed steps**3 plan")
    target_sd_deg: float = Field(0.05, gt=0, le=10, description="adaptive: stop once the predicted SD of X's "
                                 "rotation in its worst direction is below this (and target_sd_mm is met), deg")
    target_sd_mm: float = Field(0.05, gt=0, le=10, description="adaptive: stop once the predicted SD of X's "
                                "translation in its worst direction is below this (and target_sd_deg is met), mm")
    max_acquisitions: int = Field(625, ge=10, le=100000, description="adaptive: pose budget, acquisitions "
                                  "(local-search acquisitions included); the default is the grid's 125 x 5")
    plateau_groups: int = Field(10, ge=0, le=1000, description="adaptive: stop on a plateau (stop reason "
                                "'plateau') judged over this many refits: their SDs above target, fitted as a power "
                                "of the acquisitions so far, are projected to the budget; 0: never")
    plateau_gain: float = Field(0.1, ge=0, lt=1, description="adaptive: a plateau is when the rest of the budget is "
                                "projected to shrink every SD still above its target by less than this fraction "
                                "(the SD is then held up by what more poses of this kind do not inform)")
    warmup_step_deg: float = Field(5.0, gt=0, le=15, description="adaptive: the warm-up groups, planned from the "
                                   "CAD X until X is first estimated: the reference orientation and +-this rotation "
                                   "about each image axis, deg")
    warmup_spacing_mm: float = Field(5.0, gt=0, le=100, description="adaptive: the warm-up groups' virtual "
                                     "phantom edge length (spacing_mm of theirs), mm")
    candidate_range_deg: float = Field(10.0, gt=0, le=30, description="adaptive: candidate orientations turn the "
                                       "image axial axis (the array-to-element direction: the element's directivity) "
                                       "at most this far from the reference orientation, deg")
    candidate_axial_range_deg: float = Field(10.0, gt=0, le=45, description="adaptive: and turn at most this far "
                                             "in all (rotations about the axial axis keep the element in view), deg")
    candidate_step_deg: float = Field(2.5, gt=0, le=30, description="adaptive: step of the candidate grid "
                                      "(rotations about the estimated image axes, Rx.Ry.Rz)")
    random_candidates: int = Field(200, ge=0, le=10000, description="adaptive: random candidate orientations per "
                                   "decision (within the same ranges; keyed by seed and group)")
    candidate_depths_mm: list[float] = Field(
        default_factory=lambda: [0.0, -10.0], min_length=1, max_length=5, description="adaptive: each candidate orientation "
        "also at these offsets of the element's image depth (axial) from the midplane search's, mm (negative: "
        "nearer the probe; a common range scale, the speed of sound, moves X's translation by the depth times it)")
    layout_spacing_scales: list[Annotated[float, Field(gt=0, le=4)]] = Field(
        default_factory=lambda: [1.0], min_length=1, max_length=5, description="adaptive: the chosen "
        "orientation's virtual phantom is also tried at these multiples of spacing_mm (lateral and axial extent); "
        "the layout of the largest information per second among those predicted visible is taken (default: the "
        "configured layout only; [1, 1.5] with elevation [1, 2] was measured slower to the target SD, "
        "docs/protocol.md)")
    layout_elevation_scales: list[Annotated[float, Field(gt=0, le=4)]] = Field(
        default_factory=lambda: [1.0], min_length=1, max_length=5, description="adaptive: and at these "
        "multiples of elevation_spread_mm (each pair with each spacing scale; 1 and 1: the configured layout)")
    visibility_margin: float = Field(0.9, gt=0, lt=1, description="adaptive: a candidate group is eligible only "
                                     "if every point's predicted detection probability exceeds this")
    local_search_span_mm: float = Field(1.5, ge=0, le=10, description="adaptive: a group whose first acquisition "
                                        "misses gets an elevational scan of point 0 up to +-this, mm (0: none)")
    local_search_step_mm: float = Field(0.5, gt=0, le=10, description="adaptive: step of that scan, mm")

    step_deg: float = Field(5.0, gt=0, le=30)
    steps: int = Field(5, ge=2, le=11)
    n_points: int = Field(5, ge=4, le=50, description="virtual points (robot translations) per orientation")
    spacing_mm: float = Field(10.0, gt=0, le=100, description="virtual phantom edge length (slab: lateral and "
                              "axial extent)")
    layout: Literal["slab", "tetrahedron", "grid"] = Field(
        "slab", description="virtual phantom, as TCP translations in the reference image frame's axes: slab = point 0 "
        "plus points on the lateral and axial axes (|offset| <= spacing_mm/2), elevation alternating "
        "+-elevation_spread_mm/2; tetrahedron/grid as in mapcal.calibration.synthetic.phantom_offsets_mm")
    elevation_spread_mm: float = Field(1.0, gt=0, le=10, description="slab layout: elevational (image z) extent "
                                       "of the virtual points, peak to peak, mm")
    translations_follow_orientation: bool = Field(
        True, description="each orientation's virtual phantom is a set of pure Base-frame translations along that "
        "orientation's (CAD) image axes, so its points stay in the thin imaging slab; false: the same Base vectors at "
        "every orientation, as in the paper")
    rotation_frame: Literal["image", "tcp", "base"] = Field(
        "image", description="frame whose x, y, z axes the grid rotations turn about, at the reference pose: the "
        "CAD image frame, the TCP frame (rig.tcp_offset's: the one choice whose image motion depends on the TCP "
        "driven) or the Base frame; the pivot is the element's estimated position")
    capture_lateral_mm: float = Field(15.0, gt=0, le=100, description="capture range: largest |lateral| (image x) "
                                      "of the CAD-predicted element position, mm")
    capture_depth_min_mm: float = Field(10.0, ge=0, le=500, description="capture range: smallest depth (image y), mm")
    capture_depth_max_mm: float = Field(60.0, gt=0, le=500, description="capture range: largest depth (image y), mm")
    capture_elevation_mm: float = Field(1.5, gt=0, le=20, description="capture range: largest |elevation| (image z), "
                                        "the linear array's slab half-thickness, mm")
    motion: Literal["movel", "movej", "auto"] = Field(
        "movel", description="the move between acquisitions the duration estimate and visiting order assume: moveL, "
        "moveJ to the checked joint solutions, or auto = moveJ where the backend's check gave joint solutions")
    linear_speed: float = Field(0.25, gt=0, le=3.0, description="moveL tool speed, m/s (ur_rtde default 0.25)")
    linear_acceleration: float = Field(1.2, gt=0, le=150, description="moveL tool acceleration, m/s² (default 1.2)")
    joint_speed: float = Field(1.05, gt=0, le=3.141592653589793, description="moveJ speed of the leading joint, "
                               "rad/s (ur_rtde default 1.05; UR limit 180°/s)")
    joint_acceleration: float = Field(1.4, gt=0, le=40, description="moveJ acceleration, rad/s² (default 1.4)")
    settle_time_s: float = Field(0.2, ge=0, le=10, description="wait after each moveL before acquiring on the "
                                 "physical arm, s (the simulated arm models settling: simulation.settle_time_s)")
    pipeline: bool = Field(True, description="physical arm (backend.arm = 'ur_rtde'): the next move starts as soon "
                           "as an acquisition's channel data is captured; its segmentation, writing and logging run "
                           "beside the motion in one worker thread (at most 2 captured acquisitions waiting). An "
                           "acquisition counts once it is on disk. false: each acquisition is finished before the "
                           "next move (the simulated arm always is)")

    @model_validator(mode="after")
    def _depth_range(self):
        if self.candidate_step_deg > self.candidate_range_deg:
            raise ValueError(f"protocol.candidate_step_deg ({self.candidate_step_deg:g}) must be <= "
                             f"protocol.candidate_range_deg ({self.candidate_range_deg:g})")
        if self.capture_depth_min_mm >= self.capture_depth_max_mm:
            raise ValueError(f"capture_depth_min_mm ({self.capture_depth_min_mm}) must be < capture_depth_max_mm "
                             f"({self.capture_depth_max_mm})")
        return self


Vec6 = tuple[float, float, float, float, float, float]
#: the arms' home joint angles (rad): the flange at (0.46, 0, 0.34) m, the probe straight down into the default tank
HOME_Q = {"ur5": (2.902025, -1.639964, 1.87368, -1.804512, -1.570796, -1.810364),
          "ur5e": (2.847593, -1.624783, 2.009746, -1.955759, -1.570796, -1.864796)}


class RigConfig(Section):
    """The physical set-up, shared by the simulated and the real rig (Base frame, metres unless stated).

    The default probe hangs from the flange pointing down into the tank: the TRUS shaft runs along the flange
    z axis and its side-firing linear array images sideways, so the image x (lateral) axis is the TCP z axis,
    the image y (axial) axis the TCP x axis and the image z (elevation) axis the TCP y axis.
    """

    robot: Literal["auto", "ur5", "ur5e"] = Field(
        "auto", description="the arm: ur5 (CB3) or ur5e; auto = the UR5, or under `mapcal ursim` the model its "
        "controller version drives (3.x: ur5, 5.x: ur5e); set ur5 or ur5e to insist on one (the default home_q "
        "follows it)")
    tcp_offset: Vec6 = Field((0.0,) * 6, description="ur_rtde setTcp pose of the TCP in the flange frame (m, rotvec): "
                             "the run sets it, checks it with getTCPOffset, records that TCP's poses and states X "
                             "relative to it (calibration.json \"tcp\" also gives X in the flange frame); zero: the "
                             "flange. The CAD X below is relative to this TCP")
    cad_image_to_tcp_mm: Vec3 = Field((10.0, 0.0, 220.0), description="nominal (CAD) image origin in the TCP frame, mm")
    cad_image_to_tcp_rotvec: Vec3 = Field(
        (-1.2091995761561452,) * 3, description="nominal (CAD) image orientation in the TCP frame, rotation vector (rad)"
    )
    home_q: Vec6 = Field(HOME_Q["ur5"], description="home joint angles (rad); default the UR5's, the UR5e's with "
                         "robot = \"ur5e\"")
    tank_floor_centre_m: Vec3 = (0.48, 0.0, 0.0)
    tank_inner_size_m: Vec3 = Field((0.40, 0.40, 0.30), description="inner length (x), width (y), height (z)")
    tank_wall_m: float = Field(0.01, gt=0, le=0.1)
    water_level_m: float = Field(0.27, gt=0, le=2, description="height of the water surface above the tank floor")
    element_m: Vec3 = Field((0.50, 0.0, 0.12), description="PZT element centre, Base frame")
    element_axis: Vec3 = Field((-1.0, 0.0, 0.0), description="direction the element's disc faces, Base frame")
    post_radius_m: float = Field(0.004, gt=0, le=0.05)

    @model_validator(mode="before")
    @classmethod
    def _home_follows_robot(cls, data):
        """``robot = "ur5e"`` without a ``home_q``: the UR5e's home (the UR5's would put the probe ~60 mm off)."""
        if isinstance(data, dict) and data.get("robot") == "ur5e" and "home_q" not in data:
            data = {**data, "home_q": HOME_Q["ur5e"]}
        return data

    def arm_model(self, controller_version: tuple | None = None) -> Literal["ur5", "ur5e"]:
        """The arm this rig has: ``robot``, or for ``auto`` the model a controller of ``controller_version``
        ((major, ...); 3.x CB3 -> ur5, 5.x e-Series -> ur5e) drives, ur5 without one. ValueError when an
        explicit ``robot`` contradicts the controller version."""
        by_version = None if controller_version is None else ("ur5e" if controller_version[0] >= 5 else "ur5")
        if self.robot == "auto":
            return by_version or "ur5"
        if by_version is not None and by_version != self.robot:
            version = ".".join(str(v) for v in controller_version[:3])
            raise ValueError(f"rig.robot = {self.robot!r} contradicts controller version {version} ("
                             f"{'a CB3' if by_version == 'ur5' else 'an e-Series'} controller drives a {by_version.upper()}); "
                             f"set rig.robot = {by_version!r} or \"auto\", or pose as another version")
        return self.robot


#: ISO 9283 repeatability RP = mean + 3 SD of the 3-D distance, for per-axis SD 1 (Maxwell distribution)
ISO9283_RP_PER_SD = 2 * math.sqrt(2 / math.pi) + 3 * math.sqrt(3 - 8 / math.pi)


class SimulationConfig(Section):
    """Simulated conditions (truth side). Defaults are the realistic ones the README documents."""

    array: Literal["biplane", "linear"] = Field("biplane", description="geometric rehearsal only (the acoustic "
                                                "rehearsal follows probe.biplane)")
    noise: NoiseModel = Field(NoiseModel(lateral_mm=0.15, axial_mm=0.15, elevation_mm=0.2, range_mm=0.15, midplane_mm=0.3),
                              description="geometric rehearsal only: measurement noise (the acoustic one segments)")
    robot_repeatability_mm: float = Field(
        0.1, ge=0, le=5, description="pose repeatability as robot data sheets state it (ISO 9283 RP = mean + 3 SD "
        "of the distance from the mean position; UR5 CB3: 0.1 mm); per axis SD = RP / 3.616")

    @property
    def repeatability_sd_mm(self) -> float:
        """Per-axis SD (mm) of the unmeasured TCP position error that ``robot_repeatability_mm`` (ISO 9283 RP)
        implies for an isotropic Gaussian: RP = (2 sqrt(2/pi) + 3 sqrt(3 - 8/pi)) SD = 3.616 SD."""
        return self.robot_repeatability_mm / ISO9283_RP_PER_SD
    mount_error_mm: tuple[float, float] = Field((2.0, 5.0), description="probe mount offset from CAD, min/max (mm)")
    mount_error_deg: tuple[float, float] = Field((2.0, 5.0), description="probe mount rotation from CAD, min/max (deg)")
    encoder_noise_rad: float = Field(0.0, ge=0, le=0.01, description="SD of each joint encoder reading")
    encoder_counts_per_turn: int | None = Field(None, ge=1024, le=2**24, description="joint encoder resolution: "
                                                "every reading is quantised to 2 pi / this (None: not quantised)")
    dh_error_m: float = Field(0.0, ge=0, le=0.01, description="SD of the perturbation of the DH lengths (the residual "
                              "of the arm's factory kinematic calibration; docs/simulation.md \"Error sources\")")
    dh_error_rad: float = Field(0.0, ge=0, le=0.01, description="SD of the perturbation of the DH angles")
    system_delay_s: float = Field(0.0, ge=-5e-6, le=5e-6, description="unknown system delay (electronics, the "
                                  "probe's lens): every arrival is this much later than acquisition.trigger_delay_s "
                                  "says, so every path reads c times it long; the pipeline never reads this key")
    pitch_error: float = Field(0.0, ge=0, le=0.01, description="relative SD of each array's true pitch from "
                               "probe.*.pitch_mm (drawn per run; the pipeline assumes the nominal one)")
    element_position_error_mm: float = Field(0.0, ge=0, le=0.1, description="SD per axis of each element's true "
                                             "position from the nominal layout (drawn per run)")
    convex_placement_error_mm: float = Field(0.0, ge=0, le=2, description="SD per axis of the convex array's true "
                                             "placement (its centre) from probe.convex.centre_mm")
    convex_placement_error_deg: float = Field(0.0, ge=0, le=5, description="SD per axis of the convex array's true "
                                              "rotation about its centre from probe.convex.rotation_deg")
    element_centre_offset_mm: float = Field(0.0, ge=0, le=2, description="SD per axis (Base) of the active "
                                            "element's acoustic centre from its geometric centre (drawn per run)")
    settle_time_s: float = Field(0.05, ge=0, le=5, description="time the arm settles after each motion")
    water_temperature_error_c: float = Field(
        1.0, ge=0, le=10, description="the true water temperature is drawn within +- this of medium.temperature_c")

    @model_validator(mode="after")
    def _ranges(self):
        _check_min_max("simulation", "mount_error_mm", self.mount_error_mm, lower=0.0)
        _check_min_max("simulation", "mount_error_deg", self.mount_error_deg, lower=0.0)
        return self


class BackendConfig(Section):
    """Which arm and receiver a run drives: the only switch between rehearsal and the physical rig."""

    arm: Literal["sim", "ur_rtde"] = "sim"
    receiver: Literal["sim", "npz_dir"] = "sim"
    host: str = Field("127.0.0.1", min_length=1, description="UR controller address (ur_rtde)")
    npz_dir: str | None = Field(None, description="folder a lab's DAQ program writes channel-data NPZ files into")
    receiver_timeout_s: float = Field(10.0, gt=0, le=3600, description="wait for each acquisition's file")
    npz_latest: bool = Field(False, description="take the newest new file and skip older ones (a DAQ that writes a "
                             "frame after every motion, like `mapcal ursim --daq-dir`); false: every file in order")
    workspace_min_m: Vec3 = Field((0.2, -0.4, 0.1), description="every TCP target must lie in this Base box (min)")
    workspace_max_m: Vec3 = Field((0.8, 0.4, 0.7), description="every TCP target must lie in this Base box (max)")
    save_raw: bool = Field(False, description="keep every acquisition's channel data (int16) in the run directory")

    @model_validator(mode="after")
    def _box(self):
        if not all(lo < hi for lo, hi in zip(self.workspace_min_m, self.workspace_max_m)):
            raise ValueError(f"backend.workspace_min_m {list(self.workspace_min_m)} must be below workspace_max_m "
                             f"{list(self.workspace_max_m)} on every axis")
        return self


class MidplaneConfig(Section):
    span_mm: float = Field(6.0, gt=0, le=50, description="coarse elevational scan width")
    step_mm: float = Field(0.5, gt=0, le=10, description="coarse scan step")
    extra_lateral_mm: list[float] = Field(
        default_factory=lambda: [-10.0, 10.0], max_length=10, description="lateral offsets (mm) of extra midplane "
        "searches at the reference orientation; their midplane rows pin X's rotation about the image axial axis, "
        "which the bi-plane rows (all near the planes' crossing) cannot; [] is the paper's single search")
    adaptive_lateral_mm: list[float] = Field(
        default_factory=lambda: [0.0, -14.0, 14.0], max_length=10, description="adaptive protocol: once X is first "
        "estimated, midplane re-searches along the ESTIMATED image elevation axis (pure translations) with the element "
        "at these lateral positions (relative to the reference search's), mm; their rows then replace the searches' "
        "above (along the CAD axis, biased when the mount is tilted); [] keeps those")
    adaptive_span_mm: float = Field(1.5, gt=0, le=20, description="adaptive protocol: width of each re-search's "
                                    "scan about the midplane the estimate predicts, mm")
    adaptive_step_mm: float = Field(0.25, gt=0, le=5, description="adaptive protocol: step of that scan, mm")
    expected_element_image_mm: Vec3 = Field(
        (0.0, 30.0, 0.0), description="where the element is expected in the image at home (dry-run planning, and "
        "the point the probe turns about while find_tilts_deg looks for it)")
    find_span_mm: float = Field(12.0, gt=0, le=50, description="when the first search at home sees no arrival: the "
                                "wider elevational scan tried at home and at each probe tilt, mm")
    find_step_mm: float = Field(1.0, gt=0, le=10, description="that scan's step, mm")
    find_tilts_deg: list[float] = Field(
        default_factory=lambda: [5.0, 10.0], max_length=5, description="then the probe is turned about the element's "
        "expected position by every pair of {0, ±t} (about the CAD image lateral and elevation axes), nearest first, "
        "until the wider scan sees the element (a holder far off its CAD pose); [] only widens the scan")

    @model_validator(mode="after")
    def _adaptive_step(self):
        if self.find_step_mm > self.find_span_mm:
            raise ValueError(f"midplane.find_step_mm ({self.find_step_mm:g}) must be <= midplane.find_span_mm "
                             f"({self.find_span_mm:g})")
        if any(not 0 < t <= 30 for t in self.find_tilts_deg):
            raise ValueError(f"midplane.find_tilts_deg {self.find_tilts_deg}: each must be in (0, 30] deg")
        if self.adaptive_step_mm > self.adaptive_span_mm:
            raise ValueError(f"midplane.adaptive_step_mm ({self.adaptive_step_mm:g}) must be <= "
                             f"midplane.adaptive_span_mm ({self.adaptive_span_mm:g})")
        return self


class SegmentationConfig(Section):
    """Settings of :func:`mapcal.acoustics.segmentation.segment` (TOML section ``[segmentation]``)."""

    # template and sub-sample delay
    subsample: Literal["phase", "envelope"] = Field(
        "phase", description="sub-sample delay: carrier phase (needs the pulse's phase: give 'pulse') or envelope")
    f0_hz: float | None = Field(None, gt=0, description="centre frequency override (default: the file's f0)")
    fractional_bandwidth: float = Field(0.6, gt=0.05, le=2.0, description="Gaussian template when no 'pulse'")
    # range gate and coarse search
    min_range_mm: float = Field(3.0, ge=0, le=1000, description="nearest accepted source distance from an array")
    max_range_mm: float = Field(200.0, gt=0, le=5000, description="farthest accepted source distance")
    coarse_elements: int = Field(32, ge=4, le=4096, description="linear-array elements in the coarse search")
    coarse_elements2: int = Field(32, ge=4, le=4096, description="second-array elements in its coarse search")
    detect_db: float = Field(10.0, ge=0, le=60, description="coarse detection: envelope power over noise (dB)")
    consensus_samples: float = Field(5.0, gt=0, le=200, description="coarse RANSAC inlier tolerance (samples)")
    ransac_hypotheses: int = Field(48, ge=4, le=4096, description="RANSAC hypotheses per acquisition")
    # fine picks
    gate_samples: int = Field(16, ge=2, le=256, description="half-width of the fine time gate (samples)")
    element_snr_db: float = Field(13.0, ge=0, le=60, description="matched-filter SNR for a pick in the wide gate")
    fine_consensus_samples: float = Field(2.0, gt=0, le=200, description="RANSAC tolerance on the fine picks")
    narrow_gate_samples: float = Field(3.0, gt=0, le=64, description="gate half-width around the envelope fit")
    narrow_snr_db: float = Field(8.0, ge=0, le=60, description="matched-filter SNR for a pick in the narrow gate")
    aperture_gap: int = Field(3, ge=0, le=64, description="unused elements bridged inside the receiving aperture")
    aperture_grow: int = Field(2, ge=0, le=64, description="elements a later pass may add at each aperture end")
    # phase passes
    phase_passes: int = Field(2, ge=1, le=10, description="re-reads at the fitted arrival after the envelope fit")
    phase_snr_db: float = Field(10.0, ge=0, le=60, description="matched-filter SNR for an element's phase read")
    core_db: float = Field(6.0, gt=0, le=40, description="first phase pass: elements within this of the strongest")
    core_gap: int = Field(1, ge=0, le=64, description="first phase pass: elements below core_db bridged in the core "
                          "(a dead or weak channel; not a directivity null)")
    polarity_flip: bool = Field(True, description="later phase passes accept inverted (side-lobe) pulses")
    phase_pin_periods: float = Field(0.25, gt=0, le=1, description="max envelope-fit arrival SD (periods) for phase")
    consistency_sigmas: float = Field(4.0, gt=0, le=100, description="phase fit must agree with the envelope fit")
    # robust fit
    huber_k: float = Field(2.5, gt=0, le=20, description="Huber threshold (normalised residual)")
    reject_sigmas: float = Field(5.0, gt=1, le=100, description="final rejection of residuals beyond this")
    iterations: int = Field(8, ge=1, le=100, description="Gauss-Newton iterations of the first fit")
    # acceptance ("no arrival" below these)
    min_elements: int = Field(5, ge=3, le=4096, description="fewest fitted elements for an arrival")
    min_snr_db: float = Field(6.0, ge=-20, le=80, description="acquisition SNR (strongest channel) for an arrival")
    max_sd_mm: float = Field(0.15, gt=0, le=100, description="no arrival if the fit's lateral or range SD exceeds this")
    # other
    look_back: bool = Field(False, description="delay-and-sum search for a weak direct wave before the taken arrival "
                            "(mapcal.acoustics.arrivals.look_back; experimental: off, it still makes false early picks)")
    retry_all_elements: bool = Field(True, description="redo acquisitions without an arrival with a full coarse search")
    biplane: bool = Field(True, description="use rf2/elements2_mm when present")
    seed: int = Field(0, description="seed of the RANSAC sampling")
    chunk: int = Field(128, ge=1, le=100000, description="acquisitions processed together (memory bound)")


class RecordingConfig(Section):
    """The run's rerun recording (``run.rrd`` in the run directory, mapcal.outputs.recording) and live viewers."""

    enabled: bool = Field(True, description="write the rerun recording run.rrd (false: no rerun logging at all)")
    channel_data: bool = Field(True, description="log both arrays' channel data (envelope image) per acquisition")
    decimation: int = Field(4, ge=1, le=64, description="channel-data samples per image column (max of |rf| "
                            "over each block), so the recording stays small")
    range_db: float = Field(50.0, ge=10, le=120, description="channel-data image: dB below int16 full scale "
                            "that maps to black")
    motion_hz: float = Field(25.0, ge=0, le=500, description="simulation: frames per simulated second of the "
                             "arm's motion between acquisitions (0: the settled poses only)")
    spawn: bool = Field(False, description="also start a rerun viewer on 127.0.0.1 and stream to it live")
    connect: str | None = Field(None, description="also stream live to a rerun viewer at this address: HOST:PORT "
                                "or rerun+http://HOST:PORT/proxy (the viewer's default is " + DEFAULT_VIEWER + ")")

    @field_validator("connect")
    @classmethod
    def _address(cls, value):
        if value is not None:
            grpc_url(value)
        return value


# ------------------------------------------------------------------------------ PLUS / Slicer / OpenIGTLink
class SequenceConfig(Section):
    """The run's PLUS sequence file ``run.mha`` (mapcal.outputs.sequence): one frame per acquisition, the linear array's
    channel data as a thumbnail (element x range, uint8), ProbeToReference and, once calibrated, ImageToProbe."""

    enabled: bool = Field(True, description="write run.mha at the end of every run (on request: mapcal export "
                          "RUN_DIR --format plus-sequence)")
    thumbnails: bool = Field(True, description="keep the thumbnail in every acquisition file (uint8, n_samples / "
                             "decimation rows x n_elements columns: 32 KB by default), so that run.mha has images "
                             "without backend.save_raw")
    decimation: int = Field(8, ge=1, le=64, description="channel-data samples per thumbnail row (the maximum of "
                            "|rf| over each block); 8 gives 0.296 mm rows at 40 MHz in 20 C water")
    range_db: float = Field(40.0, ge=10, le=120, description="thumbnail: dB below int16 full scale that maps to black "
                            "(40: the noise of the default 20 dB rehearsal is dark)")
    compress: bool = Field(True, description="zlib-compress run.mha's pixel data (PLUS, Slicer and ITK read it)")


class IgtlConfig(Section):
    """The live OpenIGTLink stream of a run (mapcal.outputs.igtl): 3D Slicer's OpenIGTLinkIF connects as a client."""

    enabled: bool = Field(False, description="serve the stream during mapcal run / rehearse (or: --igtl [PORT])")
    port: int = Field(18944, ge=1, le=65535, description="TCP port to listen on (OpenIGTLink's default: 18944)")
    host: str = Field("127.0.0.1", min_length=1, max_length=253,
                      description="address to listen on: loopback unless you name another (or: --igtl-host)")
    send_image: bool = Field(True, description="also send the thumbnail as an IMAGE message after every acquisition")

    @field_validator("host")
    @classmethod
    def _host(cls, value):
        if any(c.isspace() for c in value):
            raise ValueError("must be one address or host name without spaces, e.g. 127.0.0.1")
        return value


# --------------------------------------------------------------------------------------------------- study
class StudyConfig(Section):
    """``mapcal study``: the paper's simulation study (Sec. 3.2 and 4.1: Figs 7 and 8) and a Table 1 analogue.

    Defaults are the paper's grids and, where the paper is silent, its authors' published simulation code
    (github.com/hzhang61/us_calibration): the pose generator (the phantom's orientation in the image drawn
    with each XYZ Euler angle ~ N(0, rotation_sd_deg), its first point in the image midplane at the drawn
    lateral position and depth) and the phantom (layers of a square of side spacing_mm, 4 points a layer)."""

    repeats: int = Field(20, ge=1, le=100000, description="random draws per grid cell (paper: 20)")
    quick_repeats: int = Field(2, ge=1, le=100000, description="draws per cell with --quick")
    n_poses: int = Field(125, ge=4, le=100000, description="probe poses simulated per draw (paper: 125)")
    n_calibration: int = Field(60, ge=3, le=100000, description="poses calibrated from (paper: 60)")
    n_evaluation: int = Field(60, ge=1, le=100000, description="other poses evaluated on (paper: 60)")
    rotation_sd_deg: float = Field(40.0, gt=0, le=180, description="SD of each XYZ Euler angle of the phantom's "
                                   "orientation in the image (authors' code: 40)")
    lateral_range_mm: tuple[float, float] = Field((0.0, 19.2), description="the first point's lateral position, "
                                                  "uniform in this range (within the 128 x 0.3 mm aperture)")
    depth_range_mm: tuple[float, float] = Field((100.0, 140.0), description="the first point's depth, uniform")
    spacing_mm: float = Field(5.0, gt=0, le=100, description="edge of the base phantom's square (paper: 5)")
    fig7_errors_mm: list[float] = Field([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0], min_length=1, max_length=100,
                                        description="Fig 7 grid: segmentation and out-of-plane error SDs")
    quick_fig7_errors_mm: list[float] = Field([0.0, 0.5, 1.0, 2.0, 3.0, 4.0], min_length=1, max_length=100)
    fig8_points: list[int] = Field([4, 8, 12], min_length=1, max_length=20, description="phantom points, multiples "
                                   "of 4 (paper: 4, 8, 12)")
    fig8_scales: list[float] = Field([1.0, 2.0, 3.0], min_length=1, max_length=20, description="phantom scale")
    fig8_errors_mm: list[float] = Field([0.5, 1.0], min_length=1, max_length=20, description="Fig 8: each error "
                                        "(segmentation, then out-of-plane) alone at these SDs")
    segmentation_distribution: list[Literal["normal", "uniform"]] = Field(
        ["normal", "uniform"], min_length=1, max_length=2,
        description="segmentation error distributions, a sweep dimension of Figs 7-8: N(0, s) as the paper states, "
                    "U[0, s) as its authors' code draws (one name or a list)")
    noise_floor_mm: float = Field(1e-3, gt=0, le=1, description="smallest SD the estimators' noise model and the "
                                  "bound use (for an error-free axis)")
    max_sd_rotation_deg: float = Field(180.0, gt=0, le=180, description="the estimators' observability gate in "
                                       "the study (as calibration.max_sd_rotation_deg): above it a row is 'no result'; "
                                       "the default refuses only an X the data do not determine at all, since the "
                                       "study measures the errors")
    max_sd_translation_mm: float = Field(1000.0, gt=0, le=1000, description="the same for X's translation "
                                         "(as calibration.max_sd_translation_mm)")
    bound_draws: int = Field(256, ge=8, le=100000, description="X errors drawn from the Cramer-Rao covariance to "
                             "score an efficient estimator")
    table1_noise_mm: float = Field(0.5, gt=0, le=20, description="Table 1 analogue: segmentation SD, every axis")
    table1_midplane_mm: float = Field(0.3, gt=0, le=20, description="Table 1 analogue: midplane detection SD")
    table1_spacing_mm: float = Field(10.0, gt=0, le=100, description="Table 1 analogue: 5-point tetrahedron edge")
    table1_step_deg: float = Field(5.0, gt=0, le=30, description="Table 1 analogue: pose grid step (experiment: 5)")
    table1_steps: int = Field(5, ge=2, le=11, description="Table 1 analogue: steps**3 poses (experiment: 5)")
    acoustic_arrays: list[Literal["biplane", "linear"]] = Field(["biplane", "linear"], min_length=1, max_length=2)
    acoustic_snr_db: list[float] = Field([20.0, 30.0], min_length=1, max_length=10, description="acoustic mode: "
                                         "SNR at the reference depth (acquisition.snr_db)")
    acoustic_repeats: int = Field(3, ge=1, le=10000, description="acoustic mode: draws per cell (--quick: 1)")

    @field_validator("segmentation_distribution", mode="before")
    @classmethod
    def _one_or_more(cls, value):
        return [value] if isinstance(value, str) else value

    @model_validator(mode="after")
    def _consistent(self):
        if len(set(self.segmentation_distribution)) != len(self.segmentation_distribution):
            raise ValueError(f"study.segmentation_distribution lists a distribution twice: {self.segmentation_distribution}")
        if self.n_calibration + self.n_evaluation > self.n_poses:
            raise ValueError(f"study.n_calibration + study.n_evaluation ({self.n_calibration} + {self.n_evaluation}) must be "
                             f"<= study.n_poses ({self.n_poses})")
        for key in ("lateral_range_mm", "depth_range_mm"):
            _check_min_max("study", key, getattr(self, key))
        if self.depth_range_mm[0] <= 0:
            raise ValueError(f"study.depth_range_mm must be > 0 mm, got {self.depth_range_mm}")
        for key in ("fig7_errors_mm", "quick_fig7_errors_mm", "fig8_errors_mm"):
            if any(not 0 <= e <= 20 for e in getattr(self, key)):
                raise ValueError(f"study.{key} must hold errors in [0, 20] mm, got {getattr(self, key)}")
        if any(n < 4 or n % 4 for n in self.fig8_points) or max(self.fig8_points) > 40:
            raise ValueError(f"study.fig8_points must be multiples of 4 in [4, 40], got {self.fig8_points}")
        if any(not 0 < s <= 20 for s in self.fig8_scales):
            raise ValueError(f"study.fig8_scales must be in (0, 20], got {self.fig8_scales}")
        return self


# ------------------------------------------------------------------------------------------------ top level
class Config(Section):
    protocol: ProtocolConfig = ProtocolConfig()
    simulation: SimulationConfig = SimulationConfig()
    rig: RigConfig = RigConfig()
    backend: BackendConfig = BackendConfig()
    midplane: MidplaneConfig = MidplaneConfig()
    segmentation: SegmentationConfig = SegmentationConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    probe: ProbeConfig = ProbeConfig()
    source: SourceConfig = SourceConfig()
    medium: MediumConfig = MediumConfig()
    acquisition: AcquisitionConfig = AcquisitionConfig()
    acoustics: AcousticsConfig = AcousticsConfig()
    study: StudyConfig = StudyConfig()
    recording: RecordingConfig = RecordingConfig()
    sequence: SequenceConfig = SequenceConfig()
    igtl: IgtlConfig = IgtlConfig()


def _format_error(exc: ValidationError, source: str) -> str:
    err = exc.errors()[0]
    key = ".".join(str(p) for p in err["loc"]) or "<root>"
    kind = err["type"]
    if kind == "extra_forbidden":
        return f"{source}: unknown key {key!r}; check its spelling against the documented config keys"
    got = err.get("input")
    got_text = f" (got {got!r})" if got is not None and not isinstance(got, dict) else ""
    return f"{source}: key {key!r}: {err['msg']}{got_text}"


def config_from_dict(data: dict, source: str = "config") -> Config:
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        raise InputError(_format_error(exc, source)) from None


def load_config(path: str | Path | None = None) -> Config:
    """Load a TOML config (defaults for every key left out). ``None`` gives the defaults."""
    if path is None:
        return Config()
    from mapcal.fileio import input_file

    path = input_file(path, "config file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{str(path)!r} is not valid TOML: {exc}") from None
    return config_from_dict(data, str(path))
