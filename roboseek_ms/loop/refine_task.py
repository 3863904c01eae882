"""Refine every step of a task in order with CEM, in the sim world (RoboSeek's Algorithm 1 per step).

For each step, from where the refined earlier steps leave the scene (``seed``'s episode):

- a *perceived* step: the prior is the pointing prior's answer on the sim world's task camera (the
  VLM stand-in's error model), lifted with depth; N(mu0, Sigma0) around it, Sigma0 = sigma0^2 I.
  The basis, what the executor would use unrefined, is the keypoint from a noise-free pointer,
  read off the package registered into the view (``registration``) as the method does at trial
  time; the residual kept is the refined mean in the basis's frame (it carries the systematic part
  of the perception's error, such as a reconstruction's "top" keypoint 14 mm above the banana's
  centre line, into later scenes, not this scene's noise);
- a *derived* step: mu0 is the task's nominal offset in its frame step's end TCP frame, and the
  refined mean is kept as the new offset.
A step keeps its refinement only where CEM's mean beats the basis by ``min_gain`` on CEM's return,
in CEM's scene and then in validation scenes (:func:`carries_over`): a residual from a flat
landscape does not carry over to other scenes, or to the real robot. In those scenes the next
step must not do worse after the refined keypoint than after the unrefined one
(:func:`harms_next`): CEM judges a step on its own return, and Microwave Placing's pull, refined
to open the door further (0.73 -> 0.96 rad), left the push after it to miss the door (push_door
0/10 in proxy-real against 6/10 after the unrefined pull, seeds 20000-20009).
"""

from __future__ import annotations

import copy
from functools import partial

import numpy as np
import torch

from roboseek_ms.cem.objective import prepare_step_start, rollout_candidates
from roboseek_ms.cem.optimizer import CEMConfig
from roboseek_ms.cem.refine import StepRefinement, refine_step
from roboseek_ms.execute.episode import KeypointSource
from roboseek_ms.execute.robot import robot_view, true_camera
from roboseek_ms.keypoints.attention import GaussianSpace
from roboseek_ms.perception.camera import PerceptionError
from roboseek_ms.perception.pointing import OraclePointer
from roboseek_ms.perception.registration import PackageModel
from roboseek_ms.tasks.steps import step_keypoint_pose


def sim_pointer(env, pixel_noise: float = 4.0, wrong_part_prob: float = 0.0, seed: int = 0) -> OraclePointer:
    """The VLM stand-in on the sim world's task camera (the sim's own keypoints: the reconstruction's)."""
    u = env.unwrapped
    return OraclePointer(lambda st, e: step_keypoint_pose(u, st)[0][e].cpu().numpy(), lambda: true_camera(env),
                         pixel_noise=pixel_noise, wrong_part_prob=wrong_part_prob, seed=seed)


def nominal_source(env, pointer, registration: bool = False) -> KeypointSource:
    """The unrefined keypoints: ``pointer``'s perception (with ``registration``, of the sim world's
    own packages into its camera view) and the task's nominal offsets."""
    u = env.unwrapped
    models = {c: PackageModel.from_package(d, derived=partial(type(u).package_keypoints, c))
              for c, d in u.package_dirs.items()} if registration else {}
    return KeypointSource(pointer, offsets={s.name: s.offset for s in u.task_steps if s.offset is not None},
                          models=models, aliases=u.KEYPOINT_ALIASES)


def judged_return(step, reward: float, reach_gap: float) -> float:
    """A rollout's return as validation judges it: the task reward, less the reach gap on grasps."""
    return float(reward - (1.0 if step.gripper == "open_then_close" else 0.0) * reach_gap)


def validate(env, step, source: KeypointSource, refined: KeypointSource, reacher, seeds) -> tuple[list, list]:
    """CEM's return of the unrefined (``source``) and the refined keypoint of ``step`` in other
    scenes (``seeds``: each reset, its earlier steps run by ``source``), one per scene: a
    refinement CEM found in one scene is kept only where it carries over to others
    (:func:`carries_over`)."""
    base, final = [], []
    for v in seeds:
        start = prepare_step_start(env, step.name, v, reacher, source)
        start.restore(env)
        robot = robot_view(env, v)
        p0, _ = source(robot, step, start.memory)
        p1, _ = refined(robot, step, start.memory)
        (r0, _, g0), (r1, _, g1) = rollout_candidates(env, start, reacher, torch.cat([p0, p1]), [0, 1], 0.0, v)
        base.append(judged_return(step, r0, g0))
        final.append(judged_return(step, r1, g1))
    return base, final


def next_step_returns(env, step, source: KeypointSource, refined: KeypointSource, reacher,
                      seeds) -> tuple[str | None, list, list]:
    """The next task step's return after ``step`` ran with the unrefined (``source``) and with the
    refined keypoint, one pair per scene (``seeds``), the next step's own keypoint unrefined in
    both: (its name, returns after unrefined, after refined). A refinement judged on its own
    step's return alone can leave the next step worse off (:func:`harms_next`); (None, [], [])
    where ``step`` is the task's last."""
    u = env.unwrapped
    names = u.step_names
    i = names.index(step.name)
    if i + 1 >= len(names):
        return None, [], []
    nxt = u.step_by_name(names[i + 1])
    base, final = [], []
    for v in seeds:
        for src, out in ((source, base), (refined, final)):
            start = prepare_step_start(env, nxt.name, v, reacher, src)
            start.restore(env)
            p, _ = src(robot_view(env, v), nxt, start.memory)
            ((r, _, g),) = rollout_candidates(env, start, reacher, p[:1], [0], 0.0, v)
            out.append(judged_return(nxt, r, g))
    return nxt.name, base, final


def harms_next(base: list[float], final: list[float], min_gain: float) -> bool:
    """Whether a refinement leaves the next step worse off over the validation scenes (paired):
    the next step's return falls by ``min_gain`` or more on average. Unlike keeping a refinement
    (:func:`carries_over`), dropping one asks for no significance: the unrefined keypoint is the
    safe side, and the loss that matters is the next step failing in a scene or two (measured:
    Microwave Placing's refined pull left the push at the door's stop in three validation scenes and
    shut in two, a mean loss of 0.62 rad that two standard errors, 0.76, would have let through)."""
    d = np.asarray(final, dtype=float) - np.asarray(base, dtype=float)
    return d.size > 0 and float(d.mean()) <= -min_gain


MIN_GAIN = 0.05
"""The least gain on CEM's return that keeps a refinement: a twentieth of a grasp. Two grasps that
both hold differ by about 0.02 in the surface-shaping term (the TCP 2 mm nearer the surface). With
0.01, a banana grasp 7 cm off the banana's centre was kept on +0.02 in each of five validation
scenes; Drawer Placing in proxy-real (robot gap on, seeds 20000-20019) then succeeded in 75 % of
trials, and in 95 % with that refinement left out (the handle grasp's, +1.3, kept)."""


def carries_over(base: list[float], final: list[float], min_gain: float = MIN_GAIN, z: float = 2.0) -> bool:
    """Whether a refinement beats the unrefined keypoint over the validation scenes (paired, one
    return each): the gains' mean is at least ``min_gain`` and at least ``z`` standard errors, so
    that one scene's large gain does not hide losses in the others."""
    d = np.asarray(final, dtype=float) - np.asarray(base, dtype=float)
    if d.size == 0:
        return False
    se = float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else 0.0
    return float(d.mean()) >= min_gain and float(d.mean()) >= z * se


def _unrefined(step, why: str) -> dict:
    """The attention file's entry of a step CEM could not refine: its unrefined keypoint, and why."""
    if step.perceived:
        entry = {"source": "perceived", "residual_in_keypoint_frame": [0.0, 0.0, 0.0], "frame": None}
    else:
        entry = {"source": "derived", "frame": step.frame,
                 "offset": {"position": list(step.offset[0]), "quat": list(step.offset[1])}}
    return entry | {"accepted": False, "validation": None, "skipped": why}


def refine_task(env, steps: list[str], cfg: CEMConfig, reacher, seed: int = 0, pixel_noise: float = 4.0,
                sigma0: float = 0.02, min_gain: float = MIN_GAIN, pool=None, progress: bool = True,
                on_step=None, registration: bool = True,
                validation_scenes: int = 5) -> tuple[dict, dict[str, StepRefinement]]:
    """Refine ``steps`` in order (module docstring); returns the attention file's ``steps`` and
    the refinements. ``on_step(name, refinement, entry)`` is told as each step is done. A
    refinement that beats the unrefined keypoint in CEM's scene is then checked in
    ``validation_scenes`` other scenes (seeds ``seed + 1``, ...) and kept only where it beats it
    there too (:func:`carries_over`; measured: without this check, a grasp CEM moved 10 cm along the
    banana, to its tip, and a place refined for that grasp took sim success from 70 % to 5 %; with
    two validation scenes both still passed, and sim success was 10 %)."""
    u = env.unwrapped
    # the basis: noise-free perception (registered, as the method does at trial time)
    source = nominal_source(env, sim_pointer(env, 0.0, 0.0, seed), registration)
    entries, refinements = {}, {}
    for i, name in enumerate(steps):
        step = u.step_by_name(name)
        try:
            start = prepare_step_start(env, name, seed, reacher, source)
            start.restore(env)
            robot = robot_view(env, seed)
            memory = start.memory
            basis_p, basis_q = source(robot, step, memory)
            if step.perceived:
                noisy = KeypointSource(sim_pointer(env, pixel_noise, 0.0, seed * 1000 + i))
                mu0, _ = noisy(robot, step, memory)
            else:
                mu0 = basis_p
                basis_p, basis_q = memory[step.frame].frame()  # the frame the offset lives in
        except PerceptionError as e:
            # nothing to refine from in CEM's scene (the object left the camera's view: Drawer
            # Pick-Out's banana, thrown out of a reconstructed tray too shallow for it): the step
            # keeps its unrefined keypoint and the next steps are refined all the same
            entry = _unrefined(step, f"{type(e).__name__}: {e}")
            entries[name] = entry
            if on_step is not None:
                on_step(name, None, entry)
            continue
        start.restore(env)
        space0 = GaussianSpace(mu0[0].double(), torch.eye(3, dtype=torch.float64) * sigma0 ** 2)
        ref = refine_step(env, start, space0, basis_p[0], basis_q[0], cfg, reacher, pool, progress=progress)
        rep = ref.report
        if step.perceived:
            base_return = rep["return_basis"]
            accepted = rep["return_final"] >= base_return + min_gain
            residual = ref.in_basis if accepted else [0.0, 0.0, 0.0]
            entry = {"source": "perceived", "residual_in_keypoint_frame": residual, "frame": None}
        else:
            nominal = list(step.offset[0])
            # the basis rollout of a derived step sits at its frame (offset 0); judge against the nominal
            base_return = rep["return_prior"]
            accepted = rep["return_final"] >= base_return + min_gain
            entry = {"source": "derived", "frame": step.frame,
                     "offset": {"position": ref.in_basis if accepted else nominal, "quat": list(step.offset[1])}}
        validation = None
        if accepted and validation_scenes > 0:
            refined = copy.deepcopy(source)
            if entry["source"] == "perceived":
                refined.residuals[name] = entry["residual_in_keypoint_frame"]
            else:
                refined.offsets[name] = (entry["offset"]["position"], entry["offset"]["quat"])
            seeds = [seed + 1 + j for j in range(validation_scenes)]
            try:
                b, f = validate(env, step, source, refined, reacher, seeds)
            except PerceptionError as e:  # a validation scene where the step cannot be perceived
                b, f = [], []
                validation_error = f"{type(e).__name__}: {e}"
            else:
                validation_error = None
            validation = {"seeds": seeds, "return_unrefined": float(np.mean(b)) if b else None,
                          "return_refined": float(np.mean(f)) if f else None,
                          "per_scene_unrefined": b, "per_scene_refined": f,
                          "rule": "mean paired gain >= min_gain and >= 2 standard errors",
                          **({"error": validation_error} if validation_error else {})}
            kept = carries_over(b, f, min_gain)
            if kept:  # the next step, after the unrefined and after the refined keypoint
                try:
                    nxt, nb, nf = next_step_returns(env, step, source, refined, reacher, seeds)
                except PerceptionError as e:  # the next step cannot be perceived after one of them
                    nxt, kept = None, False
                    validation["next_error"] = f"{type(e).__name__}: {e}"
                if nxt is not None:
                    validation.update(next_step=nxt, next_return_unrefined=float(np.mean(nb)),
                                      next_return_refined=float(np.mean(nf)), next_per_scene_unrefined=nb,
                                      next_per_scene_refined=nf,
                                      next_rule="the next step's mean paired loss < min_gain")
                    kept = not harms_next(nb, nf, min_gain)
            if not kept:
                accepted = False
                if entry["source"] == "perceived":
                    entry["residual_in_keypoint_frame"] = [0.0, 0.0, 0.0]
                else:
                    entry["offset"]["position"] = list(step.offset[0])
        entry.update(accepted=accepted, validation=validation, cem_refined_in_frame=ref.in_basis,
                     prior={"mean": rep["mean_prior"], "cov": space0.cov.tolist()},
                     refined={"mean": rep["mean_final"], "cov": ref.result.space.cov.tolist()},
                     **{k: rep[k] for k in ("return_prior", "return_final", "return_basis", "success_prior",
                                            "success_final", "iterations", "rollouts", "wall_time_s")})
        entries[name] = entry
        refinements[name] = ref
        if entry["source"] == "perceived":
            source.residuals[name] = entry["residual_in_keypoint_frame"]
        else:
            source.offsets[name] = (entry["offset"]["position"], entry["offset"]["quat"])
        if on_step is not None:
            on_step(name, ref, entry)
    return entries, refinements
