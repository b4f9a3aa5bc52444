"""The core's configuration sections, light to import: reading a configuration loads
neither the numba kernels nor numpy's linear algebra. The code they configure imports
them from here (`firmware_py.core.control`, `firmware_py.core.tensor`).

=============  ==================================================================
controller     `ControllerConfig` (the homing law, `firmware_py.core.control`)
estimation     `EstimationConfig` (tensor estimation, `firmware_py.core.tensor` and
               the online estimator, `firmware_py.core.estimator`)
=============  ==================================================================
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from firmware_py.core.schema import STRICT

#: Frames of a still camera averaged into a reference view (the taught target view, a
#: run's initial view; `firmware_py.core.views.average_frames`) unless configured
#: otherwise.
REFERENCE_FRAMES = 10


class ControllerConfig(BaseModel):
    """The homing law (config section `controller`). Gains default to the paper's
    (section V): tau = 100 s, Th = 0.04, k1 = 0.5, k2 = 2, ksm1 = 0.02, ksm2 = 0.01,
    k_w = 0.4, M = 0.1, N = 0.05. Units: s, m, m/s, rad/s, deg where named."""

    model_config = STRICT

    strategy: Literal["aligned", "paper"] = "aligned"
    tau: float = Field(100.0, gt=0.0)
    """Duration of the position step (references 17), s."""
    th: float = Field(0.04, gt=0.0)
    """Switch threshold Th on the scale-free |det(M) * metric_normaliser|."""
    switch_test: Literal["scale_free", "printed"] = "scale_free"
    """`printed` compares the raw |det(M)| (carries 1/T_N^m) with Th, as printed (fails)."""
    k1: float = Field(0.5, ge=0.0)
    k2: float = Field(2.0, ge=0.0)
    ksm1: float = Field(0.02, gt=0.0)
    ksm2: float = Field(0.01, gt=0.0)
    k_w: float = Field(0.4, gt=0.0)
    """Orientation gain (eq. 18 and the heading law), 1/s."""
    bounded_v: float = Field(0.1, gt=0.0)
    """Gain M of the bounded law (16), m/s."""
    bounded_w: float = Field(0.05, gt=0.0)
    """Gain N of the bounded law (16), rad/s."""
    metric_normaliser: float = Field(10.0, gt=0.0)
    """T_N^m in M (m): unknown from images, so a gain; 5..40 works for scenes 10-20 m away."""
    normalisation: Literal["auto", "paper", "geometric"] = "auto"
    """How the estimate is scaled: `paper` T / sqrt(T121^2 + T212^2) (tensor.normalize),
    `geometric` T / |t1| (constant along the run, needs phi1); auto: paper for the paper
    strategy, geometric for aligned."""
    m21_sign: Literal["derived", "printed"] = "derived"
    """Lower-left entry of M: +sin(phi1)/T_N from eq. (7), or the printed minus (eq. 9)."""
    boundary_layer: float | None = Field(None, ge=0.0)
    """eps of sat(s/eps) replacing every sign(); 0 = pure sign; None = 0 for the paper
    strategy, `default_boundary_layer` for aligned."""
    default_boundary_layer: float = Field(0.001, ge=0.0)
    phi1_mode: Literal["known", "zero", "estimated"] = "estimated"
    """phi1: given to the controller (`known`), fixed to 0 (Table I, 2nd half), or from the
    tensor (tensor_pose) once the baseline determines it. A phi1 given to the
    constructor always means `known`."""
    bootstrap_speed: float = Field(0.2, ge=0.0, le=1.0)
    """Forward speed of the bootstrap arc, m/s. At 20 m from landmarks 10-30 m away the
    baseline test needs 5-8 m of baseline at 0.2 deg noise: 0.2 m/s reaches it within
    bootstrap_max_duration."""
    bootstrap_turn_rate: float = Field(0.05, ge=-1.0, le=1.0)
    """Turn rate of the bootstrap arc (avoids a baseline collinear with the target), rad/s."""
    bootstrap_turn_duration: float = Field(10.0, ge=0.0)
    """The arc turns for this long, then the bootstrap drives straight: a long arc would
    curl back and stop the baseline from growing (0.5 deg noise at 10-30 m needs ~3 m), s."""
    bootstrap_dogleg_after: float | None = Field(28.0, gt=0.0)
    """Still no trustworthy estimate after this long: the bootstrap turns in place by
    90 deg and drives on (a start heading straight at or away from the target gains
    parallax slowly; the perpendicular leg gains it faster), s (None: never)."""
    bootstrap_min_duration: float = Field(0.0, ge=0.0)
    bootstrap_max_duration: float = Field(90.0, gt=0.0)
    """After this long without a trustworthy estimate the bootstrap faults (`fault`), s
    (starts 24 m out, beyond most landmarks, need 40-55 s at 0.2 m/s and 0.2 deg, over
    60 s at 0.5 deg)."""
    bootstrap_max_distance: float | None = Field(None, gt=0.0)
    """The bootstrap faults once its commanded path is longer, m (None: 1.25 x
    bootstrap_speed x bootstrap_max_duration, 22.5 m with the defaults)."""
    bootstrap_min_conditioning: float = Field(0.02, ge=0.0)
    """phi1 estimation waits for tensor_pose.conditioning >= this (0 at the start)."""
    align_gain: float = Field(1.0, gt=0.0)
    """w = -align_gain * target bearing, 1/s."""
    align_tolerance_deg: float = Field(0.02, gt=0.0)
    """Align ends when |target bearing| < this, deg, or when the bearing changes sign
    between two cycles (estimates from bearings jitter by 0.1-0.5 deg, more than the
    tolerance). The position law removes what is left (its outputs are the target's
    position)."""
    align_timeout: float = Field(60.0, gt=0.0)
    """Align gives up (proceeds to position) after this long, s."""
    align_max_duration: float | None = Field(None, gt=0.0)
    """Align faults after this long (no usable estimate to end it), s (None: 2 x
    align_timeout)."""
    position_overtime: float | None = Field(None, ge=0.0)
    """aligned: after tau the position step goes on with the reference at 0 until the
    bounded law is active, then the final approach (`firmware_py.core.final_approach`)
    runs until the target is reached, for at most this long in all, then orientation
    starts anyway, s (None: max(tau, 60 s)). The paper strategy ends the step at tau."""
    position_settle: float = Field(5e-5, gt=0.0)
    """Final approach: every component of the averaged target position (the fraction of
    the initial distance, over `settle_window` cycles) within max(this, its standard
    error) ends the position step (1.25 mm at 25 m)."""
    terminal_time_constant: float = Field(2.0, gt=0.0)
    """aligned, final approach: T of its drive law v = sat(metric_normaliser * tz / T,
    bounded_v), a low gain whose loop averages the estimates' frame-to-frame noise (the
    bounded law's gain M / (eps d) exceeds one per cycle at a few metres), s."""
    settle_window: int = Field(20, ge=2, le=10_000)
    """aligned, final approach: cycles averaged by each measure and drive state."""
    final_iterations: int = Field(4, ge=1, le=100)
    """aligned, final approach: at most this many measure-turn-drive rounds."""
    final_turn_tolerance_deg: float = Field(0.5, gt=0.0)
    """aligned, final approach: a turn ends with the target within this bearing, deg."""
    position_max_duration: float | None = Field(None, gt=0.0)
    """The position step faults after this long (it ends by tau + position_overtime when
    its estimates are usable), s (None: 1.25 x (tau + position_overtime))."""
    position_max_distance: float | None = Field(None, gt=0.0)
    """The position step faults once its commanded path is longer, m (None: 5 x
    metric_normaliser, the controller's scale: 50 m with the paper's gains, 7.5 m with the
    room's; the approach is about as long as the start distance)."""
    turn_max_distance: float | None = Field(None, gt=0.0)
    """Align and orientation turn in place: they fault once their commanded path is
    longer, m (None: 0.1 x metric_normaliser)."""
    heading_rate_max: float = Field(0.4, gt=0.0)
    """Saturation of the align and heading laws, rad/s."""
    heading_switch_deg: float = Field(75.0, gt=0.0, lt=90.0)
    """paper strategy: eq. (18) only when |phi2| < this, else the heading law (no 180 trap)."""
    done_tolerance_deg: float = Field(0.005, gt=0.0)
    """Orientation ends when |heading| < this, deg."""
    orientation_timeout: float = Field(120.0, gt=0.0)
    """Orientation ends (done) after this long whatever the heading, s."""
    orientation_max_duration: float | None = Field(None, gt=0.0)
    """Orientation faults after this long (no usable estimate to end it), s (None: 1.5 x
    orientation_timeout)."""
    max_linear_velocity: float = Field(1.0, gt=0.0)
    max_angular_velocity: float = Field(1.5, gt=0.0)

    def overtime(self) -> float:
        """`position_overtime` resolved, s."""
        return (self.position_overtime if self.position_overtime is not None
                else max(self.tau, 60.0))

    def phase_bounds(self) -> dict[str, tuple[float, float]]:
        """Each active phase's (longest duration s, longest commanded path m), the None
        fields resolved as their docstrings say. Beyond either the controller faults."""
        scale = self.metric_normaliser
        turn = self.turn_max_distance or 0.1 * scale
        return {
            "bootstrap": (self.bootstrap_max_duration, self.bootstrap_max_distance
                          or 1.25 * self.bootstrap_speed * self.bootstrap_max_duration),
            "align": (self.align_max_duration or 2.0 * self.align_timeout, turn),
            "position": (self.position_max_duration or 1.25 * (self.tau + self.overtime()),
                         self.position_max_distance or 5.0 * scale),
            "orientation": (self.orientation_max_duration or 1.5 * self.orientation_timeout,
                            turn),
        }


class EstimationConfig(BaseModel):
    """Robust estimation of the tensor from bearing triplets (config section `estimation`)."""

    model_config = STRICT

    method: Literal["calibrated", "uncalibrated"] = "calibrated"
    """calibrated: 6-D subspace of the two extra constraints, 5-triplet samples;
    uncalibrated: all 8 elements, 7-triplet samples."""
    ransac: bool = True
    threshold_deg: float = Field(2.0, gt=0.0, le=45.0)
    """Inlier threshold of the RANSAC stage on the Sampson angular error, deg."""
    confidence: float = Field(0.999, gt=0.0, lt=1.0)
    """Probability of drawing at least one all-inlier sample (adaptive iteration count)."""
    max_iterations: int = Field(2000, ge=1)
    batch: int = Field(1, ge=1, le=4096)
    """Hypotheses between two updates of the adaptive iteration count (1: the count is
    updated after every improving hypothesis)."""
    rethreshold_sigmas: float = Field(3.0, gt=0.0)
    """After RANSAC the threshold becomes this many robust sigmas of the inlier errors."""
    min_threshold_deg: float = Field(0.02, gt=0.0)
    lo_samples: int = Field(16, ge=0, le=1024)
    """Local optimisation: least-squares fits of this many random halves of the inliers."""
    refine_iterations: int = Field(12, ge=0, le=50)
    """Sampson-weighted refits after the local optimisation (geometric refinement)."""
    min_inliers: int = Field(8, ge=5)
    max_degeneracy: float = Field(0.3, gt=0.0, le=1.0)
    """An estimate whose `degeneracy` exceeds this is not trustworthy (no baseline yet)."""
    resection: bool = True
    """Online estimation (`firmware_py.core.estimator`): once the baseline suffices, resect the
    current view against the fixed initial and target views instead of estimating a new
    tensor every frame (well posed at the target). False: the raw per-frame estimate."""
    baseline_parallax_ratio: float = Field(0.1, gt=0.0, le=1.0)
    """The initial view's geometry is fixed when the median `estimator.start_parallax`
    (noise / parallax) of the last `baseline_window` estimates is <= this."""
    baseline_window: int = Field(5, ge=1, le=100)
    triangulation_min_parallax_deg: float = Field(2.0, gt=0.0, lt=90.0)
    """Points seen from views 1 and 3 under a smaller angle are not used by the resection."""
    keyframes: int = Field(6, ge=0, le=50)
    """Resection frames kept (spread along the path) to refine the initial view's geometry
    after the baseline stage; 0 or 1: no refinement."""
    keyframe_points: int = Field(30, ge=5, le=1000)
    """Inliers kept per keyframe (evenly picked): the refinement's cost is about
    keyframes x keyframe_points (about 0.5 ms at 6 x 30)."""
    keyframe_spacing: float = Field(0.1, gt=0.0)
    """A frame becomes a keyframe this far (units of the initial distance) from the initial
    view and every kept keyframe."""
    rebaseline_after: int | None = Field(30, ge=1, le=100_000)
    """Consecutive frames whose resection fails (too few inliers) after which the initial
    view's geometry is dropped and the baseline stage starts again from the frames then
    (a wrong latch leaves too few inliers for good); None: never."""
    max_triplets: int = Field(512, ge=8, le=100_000)
    """Triplets per frame the estimator's scratch buffers are sized for at construction; a
    larger frame grows them once (one allocation in that cycle)."""
