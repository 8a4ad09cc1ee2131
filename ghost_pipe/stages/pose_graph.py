"""The Sim(3) pose graph of the refine stage, optimised with gtsam (Similarity3 factors, Levenberg-Marquardt).

Nodes are the keyframes' refined camera-to-world poses Q_k, as Sim(3) (a camera frame scaled with its
world). The stream's own poses P_k are the odometry: between consecutive keyframes it claims Q_a^-1 Q_b =
P_a^-1 P_b, in camera a's frame, with a standard deviation that grows with the square root of the frames
between them (drift is a random walk of errors made in the moving camera's frame, which is why the edges
are relative poses and not differences of world corrections: a small turn about a camera far from the
origin is then a small turn, not a turn plus a large shift). A loop between keyframes i and j measured by
a fresh window run (stages/refine.py) is an edge j -> i, with a Huber kernel (convex: a loop far from the
initial guess still pulls all the way, a wrong one is bounded). A tight prior holds node 0 at its stream
pose: the gauge (Sim(3) has 7 free directions no edge fixes). The refined world's correction of keyframe k
is then C_k = Q_k P_k^-1.

gtsam's Similarity3(R, t, s) maps p -> s (R p + t); `to_gtsam`/`from_gtsam` convert from the project's
[[s R, t], [0, 1]] (stages/sim3.py). Its tangent order is rotation (3), translation (3), log-scale (1).

The refine stage writes the graph it optimised to refine/pose_graph.json (`graph_record`): nodes (keyframe,
initial and optimised pose), edges (kind, measurement, sigmas, kernel), the gauge and the optimiser's record,
so that it can be inspected, and re-optimised without the window runs (`read_graph` + `optimise`), as
Open3D's reconstruction system keeps its pose graphs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ghost_pipe.stages import sim3

GAUGE_SIGMA = 1e-6
HUBER_K = 1.345               # in standard deviations: 95 % efficiency on Gaussian errors


@dataclass(frozen=True)
class Sigmas:
    """Standard deviations of an edge: rotation (radians), translation (world units), log-scale."""

    rotation: float
    translation: float
    scale: float

    def vector(self, factor: float = 1.0) -> np.ndarray:
        return factor * np.array([self.rotation] * 3 + [self.translation] * 3 + [self.scale])


@dataclass(frozen=True)
class Edge:
    a: int                    # node indices: the measurement is C_a^-1 C_b
    b: int
    measurement: np.ndarray   # Sim(3) 4 x 4
    sigmas: np.ndarray        # [7], gtsam's tangent order
    robust: bool


def to_gtsam(m: np.ndarray):
    import gtsam
    s, r, t = sim3.parts(m)
    return gtsam.Similarity3(gtsam.Rot3(r), np.asarray(t / s, dtype=np.float64), float(s))


def from_gtsam(g) -> np.ndarray:
    s = float(g.scale())
    return sim3.matrix(s, g.rotation().matrix(), s * np.asarray(g.translation(), dtype=np.float64))


def optimise(initial_nodes: np.ndarray, edges: list[Edge], max_iterations: int = 100) -> tuple[np.ndarray, dict]:
    """The nodes [k, 4, 4] (Sim(3)) minimising the edges' (robust) errors, node 0 held where it starts,
    from `initial_nodes`; and a record (initial and final error, iterations)."""
    import gtsam
    num_nodes = len(initial_nodes)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorSimilarity3(0, to_gtsam(initial_nodes[0]),
                                           gtsam.noiseModel.Isotropic.Sigma(7, GAUGE_SIGMA)))
    for e in edges:
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(e.sigmas, dtype=np.float64))
        if e.robust:
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K), noise)
        graph.add(gtsam.BetweenFactorSimilarity3(e.a, e.b, to_gtsam(e.measurement), noise))
    initial = gtsam.Values()
    for k in range(num_nodes):
        initial.insert(k, to_gtsam(initial_nodes[k]))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    result = optimizer.optimize()
    nodes = np.stack([from_gtsam(result.atSimilarity3(k)) for k in range(num_nodes)])
    return nodes, {"error_initial": float(graph.error(initial)), "error_final": float(graph.error(result)),
                   "iterations": int(optimizer.iterations())}


GRAPH_FORMAT = "ghost-pipe-pose-graph/1"


def graph_record(keyframes: list[int], initial_nodes: np.ndarray, edges: list[Edge], nodes: np.ndarray,
                 record: dict, max_iterations: int) -> dict:
    """The optimised graph as JSON-ready data (4 x 4 matrices as nested lists, row-major)."""
    def mat(m: np.ndarray) -> list[list[float]]:
        return np.asarray(m, dtype=np.float64).tolist()
    return {"format": GRAPH_FORMAT, "tangent_order": ["rx", "ry", "rz", "tx", "ty", "tz", "log_s"],
            "gauge": {"node": 0, "sigma": GAUGE_SIGMA}, "max_iterations": max_iterations,
            "optimiser": {"method": "gtsam Levenberg-Marquardt", **record},
            "nodes": [{"node": k, "frame": int(f), "initial": mat(initial_nodes[k]), "optimised": mat(nodes[k])}
                      for k, f in enumerate(keyframes)],
            "edges": [{"a": e.a, "b": e.b, "kind": "loop" if e.robust else "odometry",
                       "measurement": mat(e.measurement), "sigmas": [float(x) for x in e.sigmas],
                       "kernel": {"name": "huber", "k": HUBER_K} if e.robust else None} for e in edges]}


def read_graph(data: dict) -> tuple[list[int], np.ndarray, list[Edge], int]:
    """A `graph_record` back as (keyframes, initial nodes, edges, max_iterations), ready for `optimise`."""
    if data.get("format") != GRAPH_FORMAT:
        raise ValueError(f"not a {GRAPH_FORMAT} record (format {data.get('format')!r})")
    keyframes = [int(n["frame"]) for n in data["nodes"]]
    initial = np.array([n["initial"] for n in data["nodes"]], dtype=np.float64)
    edges = [Edge(int(e["a"]), int(e["b"]), np.array(e["measurement"], dtype=np.float64),
                  np.array(e["sigmas"], dtype=np.float64), e["kernel"] is not None) for e in data["edges"]]
    return keyframes, initial, edges, int(data["max_iterations"])
