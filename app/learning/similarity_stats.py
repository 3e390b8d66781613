"""From per-start measurements to eq. 17-20, the upsilon rule and bootstrap intervals.

Everything is computed from three per-start arrays, so that a result can be recomputed over any
subset of starts (a bootstrap resample) and over any set of sources (the pipeline evaluates one
source per part and combines them here with the same resample indices):

- n_step[i, st, j]: the n-step return of sub-policy j of source i from start st, in the target (eq. 18);
- phi_graph[i, st, j, v]: Shapley value of action j on state v for the graph G_i;
- phi_ref[i, st, j, v]: the same for the graph it is compared with (G_theta).

Shapley values enter as `shapley` = "signed" (mean over starts keeping the sign, so opposite effects
give a negative product) or "abs" (mean of |phi|, step 5's reading). Rows (or columns, eq. 19 as
printed) are then normalised to unit length: with row normalisation the graph term is the cosine of
G_i(j,:) and G_theta(j,:), 1 for identical graphs.
"""

from __future__ import annotations

import numpy as np

GRAPH_NORMS = ("row", "column")
WEIGHT_NORMS = ("per_dimension", "per_source")
SHAPLEY_MODES = ("signed", "abs")
UPSILON_RULES = ("auto", "spread")
INTERVAL_KEYS = ("similarity", "n_step_reward", "graph_term", "weights")


def normalise_graph(g: np.ndarray, how: str) -> np.ndarray:
    """Unit rows ('row') or unit columns ('column') of the last two axes; an all-zero row/column stays zero."""
    axis = -1 if how == "row" else -2
    norm = np.linalg.norm(g, axis=axis, keepdims=True)
    return np.divide(g, norm, out=np.zeros_like(g, dtype=float), where=norm > 0)


def similarity_weights(sim: np.ndarray, weight_norm: str = "per_dimension") -> np.ndarray:
    """Eq. 20: (Sim - min) / sum(Sim - min), over sources per dimension or over dimensions per source."""
    sim = np.asarray(sim, float)
    axis = 0 if weight_norm == "per_dimension" else 1
    shifted = sim - sim.min(axis=axis, keepdims=True)
    total = shifted.sum(axis=axis, keepdims=True)
    uniform = np.full_like(sim, 1.0 / sim.shape[axis])
    return np.where(total > 1e-12, shifted / np.where(total > 1e-12, total, 1.0), uniform)


def graphs(phi: np.ndarray, shapley: str, graph_norm: str) -> np.ndarray:
    """Connection graphs (eq. 19) from per-start Shapley values (..., starts, m, n) -> (..., m, n)."""
    g = np.abs(phi) if shapley == "abs" else np.asarray(phi, float)
    return normalise_graph(g.mean(axis=-3), graph_norm)


def criteria(n_step: np.ndarray, phi_graph: np.ndarray, phi_ref: np.ndarray, shapley: str,
             graph_norm: str) -> tuple[np.ndarray, np.ndarray]:
    """N (eq. 18) and the graph term G_i(j,:) G_theta(j,:)^T, both sources x dimensions."""
    term = np.einsum("ijv,ijv->ij", graphs(phi_graph, shapley, graph_norm), graphs(phi_ref, shapley, graph_norm))
    return np.asarray(n_step, float).mean(axis=1), term


def upsilon_value(rule: float | str, n: np.ndarray, term: np.ndarray) -> float:
    """The coefficient of eq. 17.

    The paper sets it "to balance the magnitudes of N-step reward and connection graph matrix
    criteria": "auto" is that rule, mean|N| / mean|graph term|, so both terms weigh alike in Sim.
    "spread" balances what decides the weights instead (eq. 20 only sees differences between
    sources): std over sources of N / std of the graph term, averaged over dimensions (the
    magnitude rule where there is a single source or no spread). A number is used as given.
    """
    if not isinstance(rule, str):
        return float(rule)
    magnitude = float(np.mean(np.abs(n)) / max(np.mean(np.abs(term)), 1e-12))
    if rule == "spread" and n.shape[0] > 1:
        sd_n, sd_g = float(np.mean(n.std(axis=0))), float(np.mean(term.std(axis=0)))
        if sd_n > 0 and sd_g > 1e-12:
            return sd_n / sd_g
    return magnitude


def summarise(n_step, phi_graph, phi_ref, *, shapley: str, graph_norm: str, weight_norm: str,
              upsilon: float) -> dict[str, np.ndarray]:
    """The four sources x dimensions matrices for one set of starts."""
    n, term = criteria(n_step, phi_graph, phi_ref, shapley, graph_norm)
    sim = n + upsilon * term
    return {"n_step_reward": n, "graph_term": term, "similarity": sim, "weights": similarity_weights(sim, weight_norm)}


def resample_indices(starts: int, resamples: int, seed: int) -> np.ndarray:
    """(resamples, starts) bootstrap draws of start indices, seeded, shared by every source."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xB007]))
    return rng.integers(0, starts, size=(resamples, starts))


def bootstrap_intervals(n_step, phi_graph, phi_ref, *, shapley: str, graph_norm: str, weight_norm: str,
                        upsilon: float, resamples: int, confidence: float, seed: int) -> dict[str, list]:
    """Percentile intervals (sources x dimensions x 2) of each matrix over start resamples.

    Starts are resampled jointly for all sources (their comparison is paired), upsilon is held at
    the value of the full sample.
    """
    n_step, phi_graph, phi_ref = (np.asarray(a, float) for a in (n_step, phi_graph, phi_ref))
    draws = {k: [] for k in INTERVAL_KEYS}
    for idx in resample_indices(n_step.shape[1], resamples, seed):
        out = summarise(n_step[:, idx], phi_graph[:, idx], phi_ref[:, idx], shapley=shapley,
                        graph_norm=graph_norm, weight_norm=weight_norm, upsilon=upsilon)
        for k in INTERVAL_KEYS:
            draws[k].append(out[k])
    tail = 50.0 * (1.0 - confidence)
    return {k: np.moveaxis(np.percentile(np.stack(v), [tail, 100.0 - tail], axis=0), 0, -1).tolist()
            for k, v in draws.items()}
