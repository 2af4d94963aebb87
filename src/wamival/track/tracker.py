"""The single-target tracker: Kalman filter, camera-motion carry and gated nearest-neighbour association.

A track runs over consecutive frames of detections (``FrameDetections``, each with the homography the
detector estimated into it). Its steps:

- **Step 0, the start frame.** The state is ``[x0, y0, 0, 0]`` with ``P0 = diag(initial_std)^2``, as
  the paper initialises it: by default (``update_at_start=False``) step 0 is that state, with no
  association (``detection_key`` None, ``coasted`` False, ``distance`` NaN). With
  ``update_at_start=True`` it is associated with the start frame's own detections (no carry, no
  predict) and updated when one falls within the gate, which pulls a rough start point (a click) onto
  the vehicle; from a ground-truth start it only adds the risk of taking a neighbour when the vehicle
  itself is missed on the start frame.
- **Each later frame t.** Carry the state of frame t-1 into frame t with that frame's
  ``cur_from_prev`` (:func:`wamival.track.kalman.carry_state`; a missing homography carries by the
  identity and sets ``homography_missing``; a singular one is an error), predict one frame, associate,
  then update with the accepted detection or coast (keep the prediction).
- **Halting.** A step whose covariance (after update or coast) has ``trace(P) > trace_limit`` is
  recorded with ``halted=True`` and is the last step. At most ``max_steps`` steps (step 0 included)
  are taken; a track also ends, without halting, where the detections end.

The tracker is resumable: :func:`advance` is the pure one-frame step, and :func:`resume_track` keeps a
track's steps before a frame and reruns only from there, as the adversary's replay needs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from wamival.check import check_array
from wamival.config import TrackConfig
from wamival.track.association import associate
from wamival.track.kalman import carry_state, constant_velocity_model, measurement_model, predict, update
from wamival.types import FrameDetections, GroundTruth, Track, TrackStep

__all__ = [
    "advance",
    "check_start_point",
    "initial_step",
    "resume_track",
    "run_tracker",
    "start_from_truth",
]


def _models(config: TrackConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    f, q = constant_velocity_model(1.0, config.sigma_q)
    h, r = measurement_model(config.sigma_r)
    return f, q, h, r


def _associate_and_update(
    frame_detections: FrameDetections,
    pred_mean: np.ndarray,
    pred_cov: np.ndarray,
    config: TrackConfig,
    h: np.ndarray,
    r: np.ndarray,
    homography_missing: bool,
) -> TrackStep:
    xy = frame_detections.xy
    assoc = associate(pred_mean, pred_cov, xy, H=h, R=r, gate=config.gate)
    if assoc.index is None:
        mean, cov = pred_mean, pred_cov
        key = None
    else:
        mean, cov = update(pred_mean, pred_cov, xy[assoc.index], H=h, R=r)
        key = frame_detections.detections[assoc.index].key
    return TrackStep(
        frame=frame_detections.frame,
        mean=mean,
        covariance=cov,
        predicted_mean=pred_mean,
        predicted_covariance=pred_cov,
        detection_key=key,
        detection_index=assoc.index,
        distance=assoc.distance,
        coasted=assoc.index is None,
        halted=bool(np.trace(cov) > config.trace_limit),
        homography_missing=homography_missing,
    )


def initial_step(
    start_xy: np.ndarray, frame_detections: FrameDetections, config: TrackConfig | None = None
) -> TrackStep:
    """Step 0 in the start frame: the initial state (associated with that frame's detections when
    ``config.update_at_start``).

    Parameters
    ----------
    start_xy : ndarray of shape (2,)
        Start point (x = column, y = row) in pixels of ``frame_detections.frame``.
    frame_detections : FrameDetections
        The start frame's detections (its homography is not used).
    config : TrackConfig, optional
    """
    config = config or TrackConfig()
    xy = check_array(start_xy, "start_xy", shape=(2,), finite=True).astype(np.float64)
    _, _, h, r = _models(config)
    mean = np.array([xy[0], xy[1], 0.0, 0.0])
    cov = np.diag(np.square(np.asarray(config.initial_std, dtype=np.float64)))
    if config.update_at_start:
        return _associate_and_update(frame_detections, mean, cov, config, h, r, False)
    return TrackStep(
        frame=frame_detections.frame, mean=mean, covariance=cov,
        predicted_mean=mean, predicted_covariance=cov,
        detection_key=None, detection_index=None, distance=float("nan"), coasted=False,
        halted=bool(np.trace(cov) > config.trace_limit),
    )


def advance(
    previous: TrackStep, frame_detections: FrameDetections, config: TrackConfig | None = None
) -> TrackStep:
    """One tracker step into the next frame: carry, predict, associate, update or coast, halt check.

    Parameters
    ----------
    previous : TrackStep
        The step of frame ``frame_detections.frame - 1``; must not have halted.
    frame_detections : FrameDetections
        The next frame's detections and the homography estimated into it (None: identity carry).
    config : TrackConfig, optional

    Raises
    ------
    ValueError
        When the frames are not consecutive, ``previous`` halted, or the homography is singular.
    """
    config = config or TrackConfig()
    if frame_detections.frame != previous.frame + 1:
        raise ValueError(
            f"cannot advance from frame {previous.frame} to frame {frame_detections.frame}; "
            "give the detections of the next frame"
        )
    if previous.halted:
        raise ValueError(f"the track halted at frame {previous.frame}; it cannot be advanced")
    f, q, h, r = _models(config)
    missing = frame_detections.cur_from_prev is None
    if missing:
        mean, cov = previous.mean, previous.covariance
    else:
        try:
            mean, cov = carry_state(
                previous.mean, previous.covariance, frame_detections.cur_from_prev,
                carry_velocity=config.carry_velocity,
            )
        except ValueError as exc:
            raise ValueError(
                f"frame {frame_detections.frame}: {exc}; fix the registration of this frame or drop "
                "its homography (the tracker then carries by the identity)"
            ) from None
    pred_mean, pred_cov = predict(mean, cov, F=f, Q=q)
    return _associate_and_update(frame_detections, pred_mean, pred_cov, config, h, r, missing)


def _by_frame(detections: Sequence[FrameDetections]) -> dict[int, FrameDetections]:
    out: dict[int, FrameDetections] = {}
    for fd in detections:
        if fd.frame in out:
            raise ValueError(f"detections hold frame {fd.frame} twice; give each frame once")
        out[fd.frame] = fd
    return out


def _continue(
    steps: list[TrackStep], frames: dict[int, FrameDetections], config: TrackConfig
) -> list[TrackStep]:
    last = max(frames)
    while len(steps) < config.max_steps and not steps[-1].halted:
        nxt = steps[-1].frame + 1
        if nxt > last:
            break
        if nxt not in frames:
            raise ValueError(
                f"detections skip frame {nxt} (have frames up to {last}); give every frame, "
                "an empty FrameDetections where a frame has no detections"
            )
        steps.append(advance(steps[-1], frames[nxt], config))
    return steps


def check_start_point(start_xy: np.ndarray, frame_shape: tuple[int, int]) -> np.ndarray:
    """Return ``start_xy`` (2,) as float64, or raise ``ValueError`` when it lies outside the frame.

    ``frame_shape`` is (H, W); a point is inside when ``0 <= x <= W - 1`` and ``0 <= y <= H - 1``.
    """
    xy = check_array(start_xy, "start_xy", shape=(2,), finite=True).astype(np.float64)
    height, width = frame_shape
    if not (0 <= xy[0] <= width - 1 and 0 <= xy[1] <= height - 1):
        raise ValueError(
            f"start point ({xy[0]:g}, {xy[1]:g}) lies outside the frame (x in 0..{width - 1}, "
            f"y in 0..{height - 1}); give a point inside the frame as X,Y (x = column, y = row)"
        )
    return xy


def run_tracker(
    detections: Sequence[FrameDetections],
    *,
    start_xy: np.ndarray,
    start_frame: int,
    config: TrackConfig | None = None,
    frame_shape: tuple[int, int] | None = None,
    target_id: int | None = None,
) -> Track:
    """Track one target from ``start_xy`` in ``start_frame`` over consecutive frames of detections.

    Parameters
    ----------
    detections : sequence of FrameDetections
        Frames from ``start_frame`` on (others are ignored), consecutive.
    start_xy : ndarray of shape (2,)
        Start point (x = column, y = row) in pixels of the start frame.
    start_frame : int
        1-based frame number of step 0.
    config : TrackConfig, optional
        Defaults are the paper's values.
    frame_shape : (H, W), optional
        When given, a start point outside the frame is an error.
    target_id : int, optional
        The ground-truth vehicle, recorded in the track.

    Returns
    -------
    Track
        At most ``config.max_steps`` steps; shorter when it halted or the detections ended.
    """
    config = config or TrackConfig()
    xy = check_array(start_xy, "start_xy", shape=(2,), finite=True).astype(np.float64)
    if frame_shape is not None:
        check_start_point(xy, frame_shape)
    frames = _by_frame(detections)
    if start_frame not in frames:
        have = f"frames {min(frames)}..{max(frames)}" if frames else "no frames"
        raise ValueError(
            f"no detections for the start frame {start_frame} (have {have}); pick a start frame in range"
        )
    steps = _continue([initial_step(xy, frames[start_frame], config)], frames, config)
    return Track(tuple(steps), start_frame, xy, target_id)


def resume_track(
    track: Track, detections: Sequence[FrameDetections], *, from_frame: int, config: TrackConfig | None = None
) -> Track:
    """Keep ``track``'s steps before ``from_frame`` and rerun the tracker from there on ``detections``.

    The result equals ``run_tracker`` on detections that agree with the original ones before
    ``from_frame`` and are ``detections`` from it on, at the cost of the steps from ``from_frame`` only.
    A track that halted or ended before ``from_frame`` is returned as it is.
    """
    config = config or TrackConfig()
    if from_frame <= track.start_frame:
        return run_tracker(
            detections, start_xy=track.start_xy, start_frame=track.start_frame, config=config,
            target_id=track.target_id,
        )
    kept = [s for s in track.steps if s.frame < from_frame]
    if len(kept) < from_frame - track.start_frame or kept[-1].halted:
        return Track(tuple(kept), track.start_frame, track.start_xy, track.target_id)
    steps = _continue(kept, _by_frame(detections), config)
    return Track(tuple(steps), track.start_frame, track.start_xy, track.target_id)


def start_from_truth(
    truths: Mapping[int, GroundTruth] | Sequence[GroundTruth], vehicle_id: int, frame: int
) -> np.ndarray:
    """The (2,) position of ground-truth vehicle ``vehicle_id`` in ``frame``: a track's start point.

    Raises
    ------
    ValueError
        When there is no ground truth for ``frame``, or the vehicle is not in it (naming some ids that are).
    """
    by_frame = dict(truths) if isinstance(truths, Mapping) else {gt.frame: gt for gt in truths}
    if frame not in by_frame:
        have = f"frames {min(by_frame)}..{max(by_frame)}" if by_frame else "no frames"
        raise ValueError(
            f"no ground truth for frame {frame} (have {have}); pick a frame with ground truth"
        )
    pos = by_frame[frame].position_of(vehicle_id)
    if pos is None:
        ids = by_frame[frame].ids
        some = ", ".join(str(i) for i in ids[:10]) + (" ..." if len(ids) > 10 else "")
        raise ValueError(
            f"vehicle {vehicle_id} is not in frame {frame}; vehicles there: {some or 'none'}"
        )
    return pos
