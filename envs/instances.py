"""One target's prediction inputs from a window of agent states: the single code path behind the
datasets' instances (:func:`training.datagen.extract_instances`) and the inputs the environments
serve to a predictor at run time (``IntersectionConfig.observe_neighbour_inputs``), so that what a
predictor reads inside a policy's loop is exactly what it was trained on."""

from __future__ import annotations

import numpy as np

from .geometry import world_to_target

__all__ = ["target_inputs"]


def target_inputs(xy: np.ndarray, state: np.ndarray, valid: np.ndarray, cls: np.ndarray, target: int,
                  origin: np.ndarray, heading: float, extents: tuple[float, float, float],
                  max_neighbours: int) -> dict[str, np.ndarray]:
    """The history and the neighbours of agent ``target`` in its own target frame.

    For A agent slots over a window of T samples (oldest first, the last one the prediction time):
    ``xy`` [T, A, 2] world positions, ``state`` [T, A, 3] (v, a, yaw_rate), ``valid`` [T, A] (the
    slot held its current agent at that sample; ``valid[-1]`` says who is present), ``cls`` [A] the
    classes at the prediction time; ``origin`` [2] and ``heading`` (rad) the target's pose at the
    prediction time (the frame's origin); ``extents`` = (ahead, behind, side) m of the interaction
    space (an agent is a neighbour if its position at the prediction time lies in it);
    ``max_neighbours`` the most neighbours kept, nearest first.

    Returns ``hist`` [T, 5] (x, y, v, a, yaw_rate of the target, as stored, unmasked), ``nb_hist``
    [Nmax, T, 5] (zero where invalid and in padding rows), ``nb_mask`` [Nmax, T] bool, ``nb_cls``
    [Nmax] int8 (-1 padding) and ``nb_slot`` [n] (the neighbours' slots, nearest first).
    """
    ahead, behind, side = extents
    T = xy.shape[0]
    cur = world_to_target(xy[-1], origin, heading)  # [A, 2]
    inside = valid[-1] & (np.abs(cur[:, 0]) <= side) & (cur[:, 1] <= ahead) & (cur[:, 1] >= -behind)
    inside[target] = False
    nb = np.flatnonzero(inside)
    nb = nb[np.argsort(np.hypot(cur[nb, 0], cur[nb, 1]), kind="stable")][:max_neighbours]
    sel = np.concatenate(([target], nb))
    st = np.concatenate((world_to_target(xy[:, sel], origin, heading), state[:, sel]), -1).astype(np.float32)
    nb_hist = np.zeros((max_neighbours, T, 5), np.float32)
    nb_mask = np.zeros((max_neighbours, T), bool)
    nb_cls = np.full(max_neighbours, -1, np.int8)
    m = valid[:, nb].T  # [n, T]
    nb_hist[: len(nb)] = np.where(m[..., None], st[:, 1:].transpose(1, 0, 2), 0.0)
    nb_mask[: len(nb)] = m
    nb_cls[: len(nb)] = cls[nb]
    return {"hist": st[:, 0], "nb_hist": nb_hist, "nb_mask": nb_mask, "nb_cls": nb_cls, "nb_slot": nb}
