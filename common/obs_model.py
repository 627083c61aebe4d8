"""The observation model (paper III-B-2, eqs 12-13), in log space, vectorised over hypotheses.

A hypothesis here is one finger's 4 joint angles (`finger`, `angles_rad`); the root pose is
given per camera (`root2cam`). The terms of one finger depend on that finger and the root
only, so all fingers' hypotheses are scored in one batch and the best is chosen per finger.

Terms (each a log-probability up to a constant; eq 13 multiplies them, so they add here):
- edge (eq 12): at N points on the projected finger outline, clutter is a Poisson process of
  density lambda along the normal, the true edge is missed with probability q and found with
  Gaussian error sigma: log(1 + sum_k exp(-d_k^2 / 2 sigma^2) / (sqrt(2 pi) sigma q lambda)).
- colour / silhouette: points on the projected finger axis should lie on the glove segment
  (the hand mask the camera agent computed from the glove colour histogram).
- end effector (eq 12 form over all detected fingertip features, weighted by the feature's
  class probability for this finger).
- prediction (eq 10): a sum of normals at the 0th..3rd order extrapolations, sigma growing
  with the extrapolation period.
- canonical posture prior: a Gaussian per finger fitted on posture data.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from common.camera import CameraModel
from common.hand_model import HandModel
from common.kernel_loader import compiled_loops
from common.kinematics import N_POINTS, POINT_RING, chain_points
from common.observation import CameraObservation

_SQRT_2PI = float(np.sqrt(2.0 * np.pi))


@dataclass(frozen=True)
class ObsModelConfig:
    """Named, unit-bearing parameters of the observation model."""

    edge_sigma_px: float = 1.5  # projected-edge accuracy
    edge_q: float = 0.3  # probability that the true edge is not detected
    edge_lambda_per_px: float = 0.15  # clutter edge density along the normal
    edge_search_px: int = 6  # +- range searched along the normal
    samples_per_link: int = 4
    silhouette_inside_prob: float = 0.9  # axis point on the glove segment when correct
    tip_sigma_px: float = 3.0
    tip_q: float = 0.2  # fingertip feature missed or occluded
    tip_lambda_per_px2: float = 2e-4  # clutter density of fingertip features
    # eq 12's q only for rings a hypothesis shows (one hidden behind the palm or outside the image
    # explains a missing feature). The type2 tracker switches it on (TrackerConfig.
    # occlusion_aware_tip, measured there); < 0.1 ms per frame set in the compiled kernel.
    occlusion_aware_tip: bool = False
    prediction_sigma_rad: float = 0.08  # at zero extrapolation period
    prediction_sigma_rate_rad_per_s: float = 1.5
    weight_edge: float = 1.0
    weight_silhouette: float = 1.0
    weight_tip: float = 1.0
    weight_prediction: float = 1.0
    weight_prior: float = 1.0

    def replace(self, **kw) -> ObsModelConfig:
        return ObsModelConfig(**{**asdict(self), **kw})


@dataclass(frozen=True)
class PosturePrior:
    """Canonical posture prior (paper III-A-4): one Gaussian per finger over its 4 DOF, and
    (from version 2 files) the joint Gaussian over all 20 finger DOF.

    The joint Gaussian carries the coupling between fingers (the ring finger curls with the
    middle and little fingers): `conditional(fingers)` gives each finger's Gaussian given the
    other four fingers' angles, which settles a finger that no camera sees."""

    mean_rad: np.ndarray  # (5, 4)
    precision: np.ndarray  # (5, 4, 4) inverse covariance
    log_norm: np.ndarray  # (5,)
    source: str = ""
    joint_cov: np.ndarray | None = None  # (20, 20) covariance of all finger DOF, floor included
    # (from version 3 files) a Gaussian mixture over all 20 DOF, for fingers no camera sees
    # (`conditional_mixture`): weights (K,), means (K, 20), covariances (K, 20, 20).
    mixture: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @staticmethod
    def fit(finger_angles_rad: np.ndarray, source: str = "", floor_rad: float = 0.02,
            components: int = 0, mixture_floor_rad: float = 0.05) -> PosturePrior:
        """Fit on (N, 20) or (N, 5, 4) postures; `floor_rad` keeps every variance above floor^2.
        `components` > 0 also fits a Gaussian mixture of that many components (EM), each
        covariance with `mixture_floor_rad`^2 added."""
        a = np.asarray(finger_angles_rad, dtype=float).reshape(-1, 20)
        if len(a) < 10:
            raise ValueError(f"posture prior needs at least 10 postures, got {len(a)}")
        joint = np.cov(a, rowvar=False) + floor_rad**2 * np.eye(20)
        prior = PosturePrior._from_joint(a.mean(axis=0), joint, source)
        if components > 0:  # every k-th posture, at most ~6000: 30 fps motion is redundant, EM is slow
            sub = a[::max(1, len(a) // 6000)]
            prior = replace(prior, mixture=fit_mixture(sub, components, mixture_floor_rad))
        return prior

    @staticmethod
    def _from_joint(mean20: np.ndarray, joint_cov: np.ndarray, source: str) -> PosturePrior:
        cov = np.stack([joint_cov[4 * f:4 * f + 4, 4 * f:4 * f + 4] for f in range(5)])
        log_norm = -0.5 * (4 * np.log(2 * np.pi) + np.linalg.slogdet(cov)[1])
        return PosturePrior(mean20.reshape(5, 4), np.linalg.inv(cov), log_norm, source, joint_cov)

    @cached_property
    def _conditional_terms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per finger: the other fingers' DOF (5, 16), the gain (5, 4, 16) on their deviation
        from the mean, the conditional precision (5, 4, 4) and log normaliser (5,)."""
        C = self.joint_cov
        rests, gains, precisions, log_norms = [], [], [], []
        for f in range(5):
            own = np.arange(4 * f, 4 * f + 4)
            rest = np.setdiff1d(np.arange(20), own)
            gain = np.linalg.solve(C[np.ix_(rest, rest)], C[np.ix_(rest, own)]).T  # (4, 16)
            cov = C[np.ix_(own, own)] - gain @ C[np.ix_(rest, own)]
            rests.append(rest)
            gains.append(gain)
            precisions.append(np.linalg.inv(cov))
            log_norms.append(-0.5 * (4 * np.log(2 * np.pi) + np.linalg.slogdet(cov)[1]))
        return np.stack(rests), np.stack(gains), np.stack(precisions), np.array(log_norms)

    @property
    def has_joint(self) -> bool:
        return self.joint_cov is not None

    def conditional(self, fingers_rad: np.ndarray) -> PosturePrior:
        """Each finger's Gaussian given the other fingers at `fingers_rad` (5, 4): a per-finger
        prior (without a joint part). Needs the joint covariance."""
        if self.joint_cov is None:
            raise ValueError("this posture prior has no joint covariance (a version 1 file); refit it")
        rest, gain, precision, log_norm = self._conditional_terms
        dev = (np.asarray(fingers_rad, float) - self.mean_rad).reshape(20)
        mean = self.mean_rad + np.einsum("fij,fj->fi", gain, dev[rest])
        return PosturePrior(mean, precision, log_norm, self.source)

    def log_prob(self, finger: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
        """Per-row log density: finger (H,) int, angles (H, 4) -> (H,)."""
        d = angles_rad - self.mean_rad[finger]
        return self.log_norm[finger] - 0.5 * np.einsum("hi,hij,hj->h", d, self.precision[finger], d)

    def _check_mixture(self) -> None:
        if self.mixture is None:
            raise ValueError("this posture prior has no mixture (a version 1 or 2 file); refit it")

    def _mixture_given(self, given: tuple[bool, ...]) -> tuple[np.ndarray, ...]:
        """Per component, for one set of `given` fingers: their rows g (20,), the log weight
        plus their marginal's log normaliser (K,) and precision (K, G, G), the gain (K, H, G)
        of the other DOF on their deviation, and each other finger's conditional precision
        (K, 5, 4, 4) and log normaliser (K, 5) (zero rows for the given fingers). Cached."""
        cache = self.__dict__.setdefault("_mixture_cache", {})
        out = cache.get(given)
        if out is not None:
            return out
        w, mu, cov = self.mixture
        K = len(w)
        g = np.repeat(np.asarray(given, bool), 4)
        C_gg, C_hg = cov[:, g][:, :, g], cov[:, ~g][:, :, g]
        P_gg = np.linalg.inv(C_gg) if g.any() else np.zeros((K, 0, 0))
        log_det = np.linalg.slogdet(C_gg)[1] if g.any() else 0.0
        log_w = np.log(w) - 0.5 * (log_det + g.sum() * np.log(2 * np.pi))
        gain = np.einsum("khi,kij->khj", C_hg, P_gg)
        cov_h = cov[:, ~g][:, :, ~g] - np.einsum("khi,kji->khj", gain, C_hg)
        precision, log_norm = np.zeros((K, 5, 4, 4)), np.zeros((K, 5))
        for j, f in enumerate(np.flatnonzero(~np.asarray(given, bool))):
            block = cov_h[:, 4 * j:4 * j + 4, 4 * j:4 * j + 4]
            precision[:, f] = np.linalg.inv(block)
            log_norm[:, f] = -0.5 * (4 * np.log(2 * np.pi) + np.linalg.slogdet(block)[1])
        out = cache[given] = (g, log_w, P_gg, gain, precision, log_norm)
        return out

    @cached_property
    def _mixture_each(self) -> tuple[np.ndarray, ...]:
        """Per component k and finger f given all other fingers: their marginal's mean (K, 5, 16),
        precision (K, 5, 16, 16) and log weight + log normaliser (K, 5), the gain (K, 5, 4, 16),
        the conditional precision (K, 5, 4, 4) and log normaliser (K, 5)."""
        w, mu, cov = self.mixture
        rest_idx = self._conditional_terms[0]  # (5, 16)
        K = len(w)
        m_rest, p_rest, l_rest = np.empty((K, 5, 16)), np.empty((K, 5, 16, 16)), np.empty((K, 5))
        gains, p_own, l_own = np.empty((K, 5, 4, 16)), np.empty((K, 5, 4, 4)), np.empty((K, 5))
        for f in range(5):
            own, rest = np.arange(4 * f, 4 * f + 4), rest_idx[f]
            C_rr, C_ro = cov[:, rest][:, :, rest], cov[:, rest][:, :, own]
            p_rest[:, f] = np.linalg.inv(C_rr)
            gains[:, f] = np.swapaxes(np.einsum("kij,kjo->kio", p_rest[:, f], C_ro), 1, 2)
            c_own = cov[:, own][:, :, own] - np.einsum("kai,kib->kab", gains[:, f], C_ro)
            m_rest[:, f] = mu[:, rest]
            l_rest[:, f] = np.log(w) - 0.5 * (16 * np.log(2 * np.pi) + np.linalg.slogdet(C_rr)[1])
            p_own[:, f] = np.linalg.inv(c_own)
            l_own[:, f] = -0.5 * (4 * np.log(2 * np.pi) + np.linalg.slogdet(c_own)[1])
        return rest_idx, m_rest, p_rest, l_rest, gains, p_own, l_own

    @cached_property
    def _mixture_each_compiled(self) -> tuple[np.ndarray, ...]:
        """_mixture_each contiguous for the compiled loop (p_rest, gains transposed on their last
        two axes), and its finger-major p_own, l_own."""
        rest_idx, m_rest, p_rest, l_rest, gains, p_own, l_own = self._mixture_each
        c = np.ascontiguousarray
        return (c(rest_idx, np.int64), c(m_rest), c(np.swapaxes(p_rest, 2, 3)), c(l_rest),
                c(np.swapaxes(gains, 2, 3)), c(self.mixture[1], float),
                c(l_own.T), c(np.swapaxes(p_own, 0, 1)))

    def conditional_mixture_each(self, fingers_rad: np.ndarray) -> MixtureConditional:
        """Each finger's mixture given all the other fingers at `fingers_rad` (5, 4) (the
        mixture's `conditional`). Needs a mixture. Compiled (common/mixture_kernel.py) when
        numba is there; `_conditional_mixture_each_numpy` is the reference."""
        kernel = _mixture_kernel()
        if kernel is None:
            return self._conditional_mixture_each_numpy(fingers_rad)
        self._check_mixture()
        rest_idx, m_rest, p_rest, l_rest, gains, mu, l_own_f, p_own_f = self._mixture_each_compiled
        K = len(mu)
        log_w, mean, log_norm = np.empty((5, K)), np.empty((5, K, 4)), np.empty((5, K))
        kernel[0](_as20(fingers_rad), rest_idx, m_rest, p_rest, l_rest, gains, mu, l_own_f,
                  log_w, mean, log_norm)
        return MixtureConditional(log_w, mean, p_own_f, log_norm)

    def _conditional_mixture_each_numpy(self, fingers_rad: np.ndarray) -> MixtureConditional:
        self._check_mixture()
        rest_idx, m_rest, p_rest, l_rest, gains, p_own, l_own = self._mixture_each
        x = np.asarray(fingers_rad, float).reshape(20)
        dev = x[rest_idx][None] - m_rest  # (K, 5, 16)
        log_w = l_rest - 0.5 * np.einsum("kfi,kfi->kf", np.einsum("kfij,kfj->kfi", p_rest, dev), dev)
        top = log_w.max(axis=0)
        log_w = log_w - (top + np.log(np.exp(log_w - top).sum(axis=0)))
        mean = self.mixture[1].reshape(-1, 5, 4) + np.einsum("kfij,kfj->kfi", gains, dev)  # (K, 5, 4)
        return MixtureConditional(log_w.T, np.swapaxes(mean, 0, 1), np.swapaxes(p_own, 0, 1),
                                  (log_w + l_own).T)

    def conditional_mixture(self, fingers_rad: np.ndarray, given: np.ndarray) -> MixtureConditional:
        """The mixture of the fingers not `given` (5,) bool, given those at `fingers_rad` (5, 4):
        the components reweighted by how well they explain the given fingers, each other
        finger's rows the joint conditional's marginal (hidden fingers are not conditioned on
        each other's guesses); the given fingers' means are their angles. Needs a mixture.
        Compiled when numba is there; `_conditional_mixture_numpy` is the reference."""
        kernel = _mixture_kernel()
        if kernel is None:
            return self._conditional_mixture_numpy(fingers_rad, given)
        self._check_mixture()
        key = tuple(bool(v) for v in given)
        cache = self.__dict__.setdefault("_mixture_cache_compiled", {})
        terms = cache.get(key)
        if terms is None:
            g, log_w0, P_gg, gain, precision, log_norm = self._mixture_given(key)
            c = np.ascontiguousarray
            terms = cache[key] = (np.flatnonzero(g), np.flatnonzero(~g), c(self.mixture[1], float),
                                  c(log_w0, float), c(P_gg), c(np.swapaxes(gain, 1, 2)),
                                  c(np.swapaxes(precision, 0, 1)),
                                  log_norm.T.copy())
        g_idx, h_idx, mu, log_w0, P_gg, gain, precision_f, log_norm_f = terms
        K = len(mu)
        log_w, mean = np.empty((1, K)), np.empty((K, 20))
        kernel[1](_as20(fingers_rad), g_idx, h_idx, mu, log_w0, P_gg, gain, log_w, mean)
        return MixtureConditional(np.repeat(log_w, 5, axis=0), np.swapaxes(mean.reshape(K, 5, 4), 0, 1),
                                  precision_f, log_w + log_norm_f)

    def _conditional_mixture_numpy(self, fingers_rad: np.ndarray, given: np.ndarray) -> MixtureConditional:
        self._check_mixture()
        mu = self.mixture[1]
        g, log_w, P_gg, gain, precision, log_norm = self._mixture_given(tuple(bool(v) for v in given))
        x = np.asarray(fingers_rad, float).reshape(20)
        dev = x[g] - mu[:, g]  # (K, G)
        log_w = log_w - 0.5 * np.einsum("ki,ki->k", np.einsum("ki,kij->kj", dev, P_gg), dev)
        log_w = log_w - (log_w.max() + np.log(np.exp(log_w - log_w.max()).sum()))
        mean = np.empty((len(mu), 20))
        mean[:, g] = x[g]
        mean[:, ~g] = mu[:, ~g] + np.einsum("khi,ki->kh", gain, dev)
        return MixtureConditional(np.repeat(log_w[None], 5, axis=0),
                                  np.swapaxes(mean.reshape(-1, 5, 4), 0, 1), np.swapaxes(precision, 0, 1),
                                  (log_w[:, None] + log_norm).T)

    def save(self, path: str | Path) -> None:
        data = {"kind": "handtrack.posture_prior", "version": 2 if self.has_joint else 1,
                "source": self.source, "mean_rad": self.mean_rad.tolist(),
                "precision": self.precision.tolist(), "log_norm": self.log_norm.tolist()}
        if self.has_joint:
            data["joint_cov_rad2"] = self.joint_cov.tolist()
        if self.mixture is not None:
            data["version"] = 3
            w, mu, cov = self.mixture
            data["mixture"] = {"weights": w.tolist(), "means_rad": mu.tolist(), "covs_rad2": cov.tolist()}
        Path(path).write_text(json.dumps(data, indent=1))

    @staticmethod
    def load(path: str | Path) -> PosturePrior:
        try:
            data = json.loads(Path(path).read_text())
            if not isinstance(data, dict) or data.get("kind") != "handtrack.posture_prior":
                raise ValueError("not a handtrack posture prior file")
            if data.get("version", 1) not in (1, 2, 3):
                raise ValueError(f"unknown version {data.get('version')!r} (this build reads 1 to 3)")
            prior = PosturePrior(np.asarray(data["mean_rad"], float).reshape(5, 4),
                                 np.asarray(data["precision"], float).reshape(5, 4, 4),
                                 np.asarray(data["log_norm"], float).reshape(5), data.get("source", ""))
            if "joint_cov_rad2" in data:
                joint = np.asarray(data["joint_cov_rad2"], float).reshape(20, 20)
                if not np.allclose(joint, joint.T) or np.any(np.linalg.eigvalsh(joint) <= 0):
                    raise ValueError("joint_cov_rad2 is not a covariance (symmetric, positive definite)")
                prior = PosturePrior(prior.mean_rad, prior.precision, prior.log_norm, prior.source, joint)
            if "mixture" in data and prior.has_joint:
                m = data["mixture"]
                w = np.asarray(m["weights"], float).reshape(-1)
                mu = np.asarray(m["means_rad"], float).reshape(len(w), 20)
                cov = np.asarray(m["covs_rad2"], float).reshape(len(w), 20, 20)
                if (np.any(w <= 0) or not np.allclose(cov, np.swapaxes(cov, 1, 2))
                        or np.any(np.linalg.eigvalsh(cov) <= 0)):
                    raise ValueError("mixture: weights must be positive, covariances positive definite")
                prior = replace(prior, mixture=(w / w.sum(), mu, cov))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{path}: cannot read posture prior ({exc})") from None
        return prior


def _mixture_kernel():
    """The compiled mixture loops (common/mixture_kernel.py), or None: use the numpy reference."""
    from common import mixture_kernel

    return mixture_kernel._load()


def _as20(fingers_rad: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(fingers_rad, float).reshape(20)


@dataclass(frozen=True)
class MixtureConditional:
    """Each finger's Gaussian mixture given the other fingers (PosturePrior.conditional_mixture)."""

    log_weight: np.ndarray  # (5, K) normalised
    mean_rad: np.ndarray  # (5, K, 4)
    precision: np.ndarray  # (5, K, 4, 4)
    log_norm: np.ndarray  # (5, K): log weight + the component's log normaliser

    def log_prob(self, finger: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
        """Per-row log density of the mixture: finger (H,) int, angles (H, 4) -> (H,). Compiled
        when numba is there; `_log_prob_numpy` is the reference."""
        kernel = _mixture_kernel()
        if kernel is None:
            return self._log_prob_numpy(finger, angles_rad)
        c = np.ascontiguousarray
        out = np.empty(len(finger))
        kernel[2](c(finger, np.int64), c(angles_rad, float), c(self.mean_rad, float),
                  c(self.precision, float), c(self.log_norm, float), out)
        return out

    def _log_prob_numpy(self, finger: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
        d = angles_rad[:, None, :] - self.mean_rad[finger]  # (H, K, 4)
        pd = np.einsum("hkij,hkj->hki", self.precision[finger], d)
        log_p = self.log_norm[finger] - 0.5 * np.einsum("hki,hki->hk", pd, d)
        top = log_p.max(axis=1)
        return top + np.log(np.exp(log_p - top[:, None]).sum(axis=1))

    def where(self, rows: np.ndarray, other: MixtureConditional) -> MixtureConditional:
        """This mixture's rows (fingers) where `rows` (5,) bool, the other's elsewhere."""
        r = np.asarray(rows, bool)
        return MixtureConditional(*(np.where(r.reshape((5,) + (1,) * (a.ndim - 1)), a, b) for a, b in zip(
            (self.log_weight, self.mean_rad, self.precision, self.log_norm),
            (other.log_weight, other.mean_rad, other.precision, other.log_norm), strict=True)))

    def modes(self, n: int) -> np.ndarray:
        """(5, n, 4) the conditional means of each finger's n heaviest components."""
        top = np.argsort(-self.log_weight, axis=1)[:, :n]
        return self.mean_rad[np.arange(5)[:, None], top]


def fit_mixture(x: np.ndarray, components: int, floor_rad: float, iterations: int = 60,
                seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gaussian mixture (weights (K,), means (K, D), covariances (K, D, D)) fitted to (N, D)
    rows by EM from a seeded k-means++ start; `floor_rad`^2 is added to every covariance."""
    x = np.asarray(x, float)
    n, dim = x.shape
    K = min(components, n)
    rng = np.random.default_rng(seed)
    centres = [x[rng.integers(n)]]
    d2 = np.sum((x - centres[0]) ** 2, axis=1)
    for _ in range(1, K):
        centres.append(x[rng.choice(n, p=d2 / d2.sum())] if d2.sum() > 0 else x[rng.integers(n)])
        d2 = np.minimum(d2, np.sum((x - centres[-1]) ** 2, axis=1))
    mu = np.stack(centres)
    resp = np.zeros((n, K))
    resp[np.arange(n), np.argmin(((x[:, None] - mu[None]) ** 2).sum(-1), axis=1)] = 1.0
    floor = floor_rad**2 * np.eye(dim)
    for _ in range(iterations):
        nk = resp.sum(axis=0) + 1e-9
        w = nk / n
        mu = (resp.T @ x) / nk[:, None]
        dev = x[None] - mu[:, None]  # (K, N, D)
        # einsum, not matmul: threaded BLAS on these thin products crawls on a loaded machine
        cov = np.einsum("kni,knj->kij", resp.T[..., None] * dev, dev) / nk[:, None, None]
        cov += floor
        quad = np.einsum("kni,kij->knj", dev, np.linalg.inv(cov))
        quad = np.einsum("kni,kni->kn", quad, dev)  # (K, N)
        log_det = np.linalg.slogdet(cov)[1]
        log_p = np.log(w)[None] - 0.5 * (quad.T + log_det + dim * np.log(2 * np.pi))
        resp = np.exp(log_p - np.logaddexp.reduce(log_p, axis=1, keepdims=True))
    return w, mu, cov


@dataclass(frozen=True)
class Prediction:
    """Eq 10 extrapolations of the finger angles: orders, postures (K, 5, 4), periods (K,)."""

    postures_rad: np.ndarray  # (K, 5, 4)
    periods_s: np.ndarray  # (K,)


@dataclass(frozen=True)
class CameraEvidence:
    """One camera's observation prepared for scoring (arrays only)."""

    cam: CameraModel
    root2cam: np.ndarray  # (4, 4)
    obs: CameraObservation
    edges: np.ndarray | None = None  # (h + 2, w + 2) bool: the ROI with a False border
    mask: np.ndarray | None = None  # (h + 2, w + 2) bool: the ROI with a False border
    roi_xy: tuple[int, int] = (0, 0)
    # (5, 4) finger angles added to every hypothesis before this camera scores it: the
    # predicted finger motion between the frame set's stamp and this camera's exposure.
    angle_shift_rad: np.ndarray | None = None

    @staticmethod
    def build(cam: CameraModel, root2cam: np.ndarray, obs: CameraObservation,
              angle_shift_rad: np.ndarray | None = None) -> CameraEvidence:
        roi = obs.roi_xywh_px or (0, 0, 0, 0)
        edges = None if obs.edges is None else _bordered(obs.edges)
        mask = None if obs.hand_mask is None else _bordered(obs.hand_mask)
        return CameraEvidence(cam, np.asarray(root2cam, float), obs, edges, mask, (roi[0], roi[1]),
                              angle_shift_rad)


def _behind_palm(cam_centre_root: np.ndarray, points_root: np.ndarray, hand: HandModel) -> np.ndarray:
    """(C, H) True where the line of sight from camera centre c (C, 3) to a point (H, 3)
    crosses the palm box (all in the root frame)."""
    lo, hi = hand.palm_box_root
    c = cam_centre_root[:, None, :]  # (C, 1, 3)
    d = (points_root if points_root.ndim == 3 else points_root[None]) - c  # (C, H, 3), the point at t = 1
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - c) / d, (hi - c) / d
    t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
    return (t_near < t_far) & (t_far > 0.0) & (t_near < 1.0 - 1e-6)


def _bordered(image: np.ndarray) -> np.ndarray:
    """A one-pixel False border: lookups clip into it instead of testing bounds."""
    out = np.zeros((image.shape[0] + 2, image.shape[1] + 2), dtype=bool)
    out[1:-1, 1:-1] = image  # cast to bool on assignment (non-zero: True), no temporary
    return out


def _per_camera(values: np.ndarray, ndim: int) -> np.ndarray:
    """(C,) -> (C, 1, ..., 1) with `ndim` axes, to broadcast against per-camera arrays."""
    return values.reshape((-1,) + (1,) * (ndim - 1))


@dataclass(frozen=True)
class _ImageStack:
    """Several cameras' bordered ROI images in one flat buffer, for one lookup over all."""

    flat: np.ndarray  # (N,) bool
    offset: np.ndarray  # (C,) int: start of each camera's image
    width: np.ndarray  # (C,) bordered width
    height: np.ndarray  # (C,)
    origin_xy: np.ndarray  # (C, 2): image pixel of the ROI's (0, 0)

    @staticmethod
    def build(images: list[np.ndarray], origins_xy: list[tuple[int, int]]) -> _ImageStack:
        sizes = np.array([im.size for im in images])
        return _ImageStack(np.concatenate([im.ravel() for im in images]), np.cumsum(sizes) - sizes,
                           np.array([im.shape[1] for im in images]), np.array([im.shape[0] for im in images]),
                           np.asarray(origins_xy, dtype=float).reshape(-1, 2))

    def to_image(self, x_px: np.ndarray, y_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel positions (C, ...) -> each camera's bordered-image coordinates, + 0.5 (so
        that truncation rounds half up)."""
        nd = x_px.ndim
        return (x_px - _per_camera(self.origin_xy[:, 0] - 1.5, nd),
                y_px - _per_camera(self.origin_xy[:, 1] - 1.5, nd))

    def lookup(self, x_px: np.ndarray, y_px: np.ndarray) -> np.ndarray:
        """Values at finite pixel positions (C, ...); outside a camera's ROI lands on its False
        border. Rounds half up (floor(x + 0.5))."""
        return self.lookup_image(*self.to_image(x_px, y_px))

    def lookup_image(self, x_img: np.ndarray, y_img: np.ndarray) -> np.ndarray:
        """`lookup` on `to_image` coordinates, which it clips in place."""
        nd = x_img.ndim
        w = _per_camera(self.width, nd)
        np.clip(x_img, 0.0, w - 0.5, out=x_img)
        np.clip(y_img, 0.0, _per_camera(self.height, nd) - 0.5, out=y_img)
        index = y_img.astype(np.intp)
        index *= w
        index += x_img.astype(np.intp)
        index += _per_camera(self.offset, nd)
        return self.flat[index]


@dataclass(frozen=True)
class _CameraStack:
    """Cameras with the same kinds of evidence, stacked (C leading) for one vectorised pass."""

    evidence: tuple[CameraEvidence, ...]
    R: np.ndarray  # (C, 3, 3) root2cam rotations
    t: np.ndarray  # (C, 3)
    cam_centre_root: np.ndarray  # (C, 3)
    fx: np.ndarray  # (C,)
    tip_px: np.ndarray  # (C, T, 2), padded far outside the image
    tip_probs: np.ndarray  # (C, T, 5), padded with 0
    edges: _ImageStack | None
    mask: _ImageStack | None
    cam_params: np.ndarray  # (C, 4) fx, fy, cx, cy (the compiled kernel's projection)
    dist: np.ndarray  # (C, 8)
    wh: np.ndarray  # (C, 2) image width, height (px)

    @staticmethod
    def build(evidence: list[CameraEvidence]) -> _CameraStack:
        C = len(evidence)
        T = np.empty((C, 4, 4))
        n_tips = max(ev.obs.n_tips for ev in evidence)
        tip_px = np.full((C, n_tips, 2), -_FAR_PX)
        tip_probs = np.zeros((C, n_tips, 5))
        cam_params, dist, wh = np.empty((C, 4)), np.empty((C, 8)), np.empty((C, 2))
        for c, ev in enumerate(evidence):
            T[c] = ev.root2cam
            n = ev.obs.n_tips
            tip_px[c, :n] = ev.obs.tip_centers_px
            tip_probs[c, :n] = ev.obs.tip_probs
            K = ev.cam.K
            cam_params[c] = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
            dist[c] = ev.cam.dist
            wh[c] = ev.cam.width_px, ev.cam.height_px
        origins = [ev.roi_xy for ev in evidence]
        first = evidence[0]
        edges = None if first.edges is None else _ImageStack.build([ev.edges for ev in evidence], origins)
        mask = None if first.mask is None else _ImageStack.build([ev.mask for ev in evidence], origins)
        R = T[:, :3, :3]
        return _CameraStack(tuple(evidence), R, T[:, :3, 3], -np.einsum("cji,cj->ci", R, T[:, :3, 3]),
                            cam_params[:, 0].copy(), tip_px, tip_probs, edges, mask, cam_params, dist, wh)

    def without_images(self) -> _CameraStack:
        """The stack of the same cameras without their edge and mask images (built once)."""
        bare = self.__dict__.get("_without_images")
        if bare is None:
            bare = replace(self, edges=None, mask=None)
            object.__setattr__(self, "_without_images", bare)  # the stack is frozen; this is a cache
        return bare

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(C, ..., 3) camera-frame points -> pixels (C, ..., 2), each by its own camera."""
        return np.stack([ev.cam.project(p) for ev, p in zip(self.evidence, points_cam, strict=True)])

    def in_image(self, px: np.ndarray) -> np.ndarray:
        return np.stack([ev.cam.in_image(p) for ev, p in zip(self.evidence, px, strict=True)])


_FAR_PX = 1e6  # where unprojectable points (behind the camera) are put: outside every image


@dataclass
class ObservationModel:
    hand: HandModel
    config: ObsModelConfig = field(default_factory=ObsModelConfig)
    prior: PosturePrior | None = None
    # "auto": the compiled image terms (common/score_kernel.py) when numba is there, else
    # numpy; "numpy": always this module's arrays (the reference the kernel is tested against).
    kernel: str = "auto"

    def __post_init__(self):
        cfg = self.config
        S = cfg.samples_per_link
        self._axis_fractions = np.linspace(0.0, 1.0, S + 2)[1:-1]  # interior samples of each link
        self._edge_offsets_px = np.arange(-cfg.edge_search_px, cfg.edge_search_px + 1, dtype=float)
        c = 1.0 / (_SQRT_2PI * cfg.edge_sigma_px * cfg.edge_q * cfg.edge_lambda_per_px)
        self._edge_weights = c * np.exp(-self._edge_offsets_px**2 / (2 * cfg.edge_sigma_px**2))
        self._sides = np.array([-1.0, 1.0])[None, :, None, None, None]
        self._stack_cache: list[tuple[tuple[int, ...], list[_CameraStack]]] = []
        self._kernel = compiled_loops(self.kernel, "score_kernel")
        self._points_kernel = compiled_loops(self.kernel, "kinematics_kernel")
        self._posture_kernel = compiled_loops(self.kernel, "posture_kernel")
        if self.kernel == "auto":
            h = self.hand
            self._hand_arrays = tuple(np.ascontiguousarray(a, float)
                                      for a in (h.base2root, h.link_lengths_m, h.ring_offsets_m))

    def finger_points(self, finger: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
        """(H,) finger ids and (H, 4) angles -> (H, 5, 3) chain points in the root frame."""
        if self._points_kernel is not None:  # the same points, compiled (common/kinematics_kernel.py)
            out = np.empty((len(finger), 5, 3))
            self._points_kernel(np.ascontiguousarray(angles_rad, float),
                                np.ascontiguousarray(finger, np.int64), *self._hand_arrays, out)
            return out
        h = self.hand
        return chain_points(angles_rad, h.base2root[finger], h.link_lengths_m[finger],
                            h.ring_offsets_m[finger])

    def _stacks(self, cameras: list[CameraEvidence]) -> list[_CameraStack]:
        """The cameras grouped by the kinds of evidence they have, stacked; the last few
        groupings are kept, as one frame set scores the same evidence several times."""
        key = tuple(id(ev) for ev in cameras)
        for k, stacks in self._stack_cache:
            if k == key:
                return stacks
        groups: dict[tuple[bool, bool], list[CameraEvidence]] = {}
        for ev in cameras:
            groups.setdefault((ev.edges is not None, ev.mask is not None), []).append(ev)
        stacks = [_CameraStack.build(g) for g in groups.values()]
        self._stack_cache = [(key, stacks)] + self._stack_cache[:3]  # the stacks hold the evidence
        return stacks

    def score_camera(self, ev: CameraEvidence, finger: np.ndarray, pts_root: np.ndarray) -> dict:
        """Per-term log-likelihoods (H,) of the hypotheses' chain points (H, 5, 3) on one camera."""
        return self._score_stack(_CameraStack.build([ev]), finger, pts_root)

    def _score_stack(self, st: _CameraStack, finger: np.ndarray, pts_root: np.ndarray) -> dict:
        """Per-term log-likelihoods (H,), summed over the stacked cameras."""
        cfg = self.config
        if self._kernel is not None and pts_root.ndim == 3:
            return self._score_stack_compiled(st, finger, pts_root)
        # pts_root (H, 5, 3), or (C, H, 5, 3) when each camera scores shifted angles.
        spec = "cij,chpj->chpi" if pts_root.ndim == 4 else "cij,hpj->chpi"
        pts_cam = np.einsum(spec, st.R, pts_root) + st.t[:, None, None, :]  # (C, H, 5, 3)
        C, n = pts_cam.shape[:2]
        out: dict[str, np.ndarray] = {}
        sampled = st.edges is not None or st.mask is not None
        S = cfg.samples_per_link
        if sampled:  # one projection for the ring, the link ends and the link axis samples
            a, b = pts_cam[:, :, 0:3], pts_cam[:, :, 1:4]  # (C, H, 3 links, 3)
            f = self._axis_fractions[:, None]
            axis_cam = a[..., None, :] + (b - a)[..., None, :] * f  # (C, H, 3, S, 3)
            stacked = np.concatenate([pts_cam[:, :, POINT_RING:POINT_RING + 1], a, b,
                                      axis_cam.reshape(C, n, 3 * S, 3)], axis=2)
        else:
            stacked = pts_cam[:, :, POINT_RING:POINT_RING + 1]
        # Points behind the camera (NaN) go far outside the image: no feature, edge or mask there.
        px = np.fmin(np.fmax(st.project(stacked), -_FAR_PX), _FAR_PX)  # fmax(NaN, x) = x
        ring_px = px[:, :, 0]  # (C, H, 2)
        # End effector: eq 12 form over all detected fingertip features.
        if st.tip_px.shape[1]:
            d2 = np.sum((ring_px[:, :, None, :] - st.tip_px[:, None]) ** 2, axis=-1)  # (C, H, T)
            w = np.swapaxes(st.tip_probs[:, :, finger], 1, 2)  # (C, H, T)
            found = np.sum(w * np.exp(-d2 / (2 * cfg.tip_sigma_px**2)), axis=2)
            norm = 2 * np.pi * cfg.tip_sigma_px**2 * cfg.tip_q * cfg.tip_lambda_per_px2
            out["tip"] = np.log1p(found / norm).sum(axis=0)
        if cfg.occlusion_aware_tip:
            # A ring the hypothesis shows to the camera is missed with probability q; one it
            # hides behind the palm (or puts outside the image) explains a missing feature.
            hidden = _behind_palm(st.cam_centre_root, pts_root[..., POINT_RING, :], self.hand)
            shown = st.in_image(ring_px) & ~hidden
            out["tip"] = out.get("tip", 0.0) + np.log(cfg.tip_q) * np.count_nonzero(shown, axis=0)
        if not sampled:
            return out
        # Pixel x and y apart (contiguous): link ends (C, H, 3), axis samples (C, H, 3, S).
        px_x, px_y = np.ascontiguousarray(px[..., 0]), np.ascontiguousarray(px[..., 1])
        axis_x, axis_y = px_x[:, :, 7:].reshape(C, n, 3, S), px_y[:, :, 7:].reshape(C, n, 3, S)
        if st.mask is not None:
            inside = st.mask.lookup(axis_x, axis_y)  # (C, H, 3, S)
            p_in = cfg.silhouette_inside_prob
            log_in, log_out = np.log(p_in), np.log(1 - p_in)
            n_in = np.count_nonzero(inside, axis=(0, 2, 3))
            out["silhouette"] = log_out * (C * 3 * S) + (log_in - log_out) * n_in
        if st.edges is not None:
            # The two outline points at +- the projected radius, probed along the link normal.
            tx, ty = px_x[:, :, 4:7] - px_x[:, :, 1:4], px_y[:, :, 4:7] - px_y[:, :, 1:4]  # (C, H, 3)
            inv_len = 1.0 / np.maximum(np.sqrt(tx * tx + ty * ty), 1e-9)
            nx, ny = (-ty * inv_len)[..., None], (tx * inv_len)[..., None]  # (C, H, 3, 1)
            radius_px = _per_camera(st.fx, 4) * self.hand.link_radii_m[finger][:, :, None] / np.maximum(
                axis_cam[..., 2], 1e-6)  # (C, H, 3, S)
            k = self._edge_offsets_px  # (K,)
            side = self._sides  # (1, 2, 1, 1, 1)
            img_x, img_y = st.edges.to_image(axis_x, axis_y)
            outline_x = img_x[:, None] + side * (radius_px * nx)[:, None]  # (C, 2, H, 3, S)
            outline_y = img_y[:, None] + side * (radius_px * ny)[:, None]
            probe_x = outline_x[..., None] + k * nx[:, None, ..., None]  # (C, 2, H, 3, S, K)
            probe_y = outline_y[..., None] + k * ny[:, None, ..., None]
            hit = st.edges.lookup_image(probe_x, probe_y)  # (C, 2, H, 3, S, K)
            found = hit.reshape(-1, len(k)).view(np.uint8) @ self._edge_weights  # c * sum_k gauss(k)
            out["edge"] = np.log1p(found).reshape(C, 2, n, 3 * S).sum(axis=(0, 1, 3))
        return out

    def _score_stack_compiled(self, st: _CameraStack, finger: np.ndarray, pts_root: np.ndarray) -> dict:
        """_score_stack by the compiled kernel (the same terms, to rounding)."""
        from common.score_kernel import score_terms

        cfg = self.config
        raw = score_terms(self._kernel, st, finger, pts_root, self)
        out: dict[str, np.ndarray] = {}
        if st.tip_px.shape[1]:
            out["tip"] = raw[:, 0]
        if cfg.occlusion_aware_tip:
            out["tip"] = out.get("tip", 0.0) + np.log(cfg.tip_q) * raw[:, 1]
        if st.mask is not None:
            p_in = cfg.silhouette_inside_prob
            log_in, log_out = np.log(p_in), np.log(1 - p_in)
            n_axis = len(st.fx) * 3 * cfg.samples_per_link
            out["silhouette"] = log_out * n_axis + (log_in - log_out) * raw[:, 2]
        if st.edges is not None:
            out["edge"] = raw[:, 3]
        return out

    def _hidden_by_others(self, cameras: list[CameraEvidence], pts_root: np.ndarray) -> np.ndarray:
        """(H,) rings the tip term counts as shown (in the image, not behind their own palm)
        that another hand hides (`obs.occluder`): their eq-12 q is taken back (issue 19)."""
        hidden = self.__dict__.get("_hidden")
        if hidden is None:  # the compiled count and its caller, looked up once per model
            from common import occluders

            kernel = occluders.hidden_kernel() if self.kernel == "auto" else None
            hidden = self._hidden = (kernel, occluders.hidden_rings_compiled)
        kernel, count_hidden = hidden
        ring = pts_root[:, POINT_RING]  # (H, 3)
        count = np.zeros(len(ring))
        for ev in cameras:
            if ev.obs.occluder is None:
                continue
            if kernel is not None:
                count_hidden(kernel, ring, ev.root2cam, ev.cam, ev.obs.occluder, self.hand, count)
                continue
            R, t = ev.root2cam[:3, :3], ev.root2cam[:3, 3]
            occ = ev.obs.occluder
            ring_cam = ring @ R.T + t
            z = ring_cam[:, 2]
            # Only rings behind the occluder's nearest point and (pinhole, a quarter image of
            # slack for the lens distortion) inside its image box can be hidden: the rest skip
            # the projection.
            with np.errstate(divide="ignore", invalid="ignore"):
                u = ev.cam.K[0, 0] * ring_cam[:, 0] / z + ev.cam.K[0, 2]
                v = ev.cam.K[1, 1] * ring_cam[:, 1] / z + ev.cam.K[1, 2]
            x0, y0, x1, y1 = occ.box_px
            sx, sy = 0.25 * ev.cam.width_px, 0.25 * ev.cam.height_px
            far = np.flatnonzero((z > occ.min_depth_m) & (u > x0 - sx) & (u < x1 + sx) & (v > y0 - sy)
                                 & (v < y1 + sy))
            if not len(far):
                continue
            ring_cam = ring_cam[far]
            px = ev.cam.project(ring_cam)
            hit = np.flatnonzero(occ.hides(px, ring_cam[:, 2]))
            if len(hit):
                count[far[hit]] += ev.cam.in_image(px[hit]) & ~_behind_palm((-R.T @ t)[None], ring[far[hit]],
                                                                            self.hand)[0]
        return count

    def score(self, finger: np.ndarray, angles_rad: np.ndarray, cameras: list[CameraEvidence],
              prediction: Prediction | None = None, prior: PosturePrior | None = None,
              points_root: np.ndarray | None = None, image_terms: bool = True
              ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Total log-score (H,) of finger hypotheses on all cameras, and the per-term sums.
        `prior` replaces the model's posture prior for this call (e.g. a conditional one);
        `points_root` are the hypotheses' chain points if already computed (`finger_points`);
        `image_terms=False` scores as if no camera had edge or mask images (the cheap terms:
        end effector, prediction, prior), on the same camera stacks as the full scoring."""
        cfg = self.config
        finger = np.asarray(finger, dtype=np.int64)
        angles_rad = np.asarray(angles_rad, dtype=float)
        pts = self.finger_points(finger, angles_rad) if points_root is None else points_root
        terms: dict[str, np.ndarray] = {}
        stacks = self._stacks(cameras)
        if not image_terms:
            # One stack of them all, as the bare cameras group (several: the terms' sums would
            # be in another order, so the bare cameras are stacked anew).
            stacks = ([stacks[0].without_images()] if len(stacks) == 1 else
                      self._stacks([replace(ev, edges=None, mask=None) for ev in cameras]))
        for st in stacks:
            st_pts = pts
            if any(ev.angle_shift_rad is not None for ev in st.evidence):
                lim = self.hand.limits_rad[finger]  # (H, 4, 2)
                st_pts = np.stack([pts if ev.angle_shift_rad is None else self.finger_points(
                    finger, np.clip(angles_rad + ev.angle_shift_rad[finger], lim[..., 0], lim[..., 1]))
                    for ev in st.evidence])
            for name, value in self._score_stack(st, finger, st_pts).items():
                terms[name] = terms.get(name, 0.0) + value
        if cfg.occlusion_aware_tip and any(ev.obs.occluder is not None for ev in cameras):
            terms["tip"] = terms.get("tip", 0.0) - np.log(cfg.tip_q) * self._hidden_by_others(cameras, pts)
        prior = prior or self.prior
        if self._posture_kernel is not None:  # the same two terms, compiled (common/posture_kernel.py)
            from common.posture_kernel import posture_terms

            pred = prediction if prediction is not None and len(prediction.periods_s) else None
            pred_term, prior_term = posture_terms(
                self._posture_kernel, finger, angles_rad, None if pred is None else pred.periods_s,
                None if pred is None else pred.postures_rad, cfg.prediction_sigma_rad,
                cfg.prediction_sigma_rate_rad_per_s, prior)
            if pred_term is not None:
                terms["prediction"] = pred_term
            if prior_term is not None:
                terms["prior"] = prior_term
        elif prediction is not None and len(prediction.periods_s):
            sigma = cfg.prediction_sigma_rad + cfg.prediction_sigma_rate_rad_per_s * prediction.periods_s
            mu = prediction.postures_rad[:, finger]  # (K, H, 4)
            d2 = np.sum((angles_rad[None] - mu) ** 2, axis=-1) / sigma[:, None] ** 2
            logn = -0.5 * d2 - 4 * np.log(sigma[:, None])
            terms["prediction"] = np.logaddexp.reduce(logn, axis=0) - np.log(len(sigma))
        if prior is not None and self._posture_kernel is None:
            terms["prior"] = prior.log_prob(finger, angles_rad)
        weights = {"edge": cfg.weight_edge, "silhouette": cfg.weight_silhouette, "tip": cfg.weight_tip,
                   "prediction": cfg.weight_prediction, "prior": cfg.weight_prior}
        total = np.zeros(len(finger))
        for name, value in terms.items():
            total = total + weights[name] * value
        return total, terms


def top_per_group(group: np.ndarray, score: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k best-scoring rows of every group (e.g. finger), in no set order."""
    order = np.lexsort((-score, group))
    g = group[order]
    first = np.concatenate([[0], np.flatnonzero(g[1:] != g[:-1]) + 1])  # not np.r_: 10 us a call
    rank = np.arange(len(g)) - np.repeat(first, np.diff(first, append=len(g)))
    return order[rank < k]


def best_per_finger(finger: np.ndarray, score: np.ndarray, n_fingers: int = 5) -> np.ndarray:
    """Row index of the best-scoring hypothesis of each finger (-1 where a finger has none)."""
    best = np.full(n_fingers, -1, dtype=np.int64)
    if len(finger) == 0:
        return best
    order = np.lexsort((-score, finger))  # by finger, best score first
    f_sorted = finger[order]
    first = np.empty(len(f_sorted), bool)
    first[0] = True
    np.not_equal(f_sorted[1:], f_sorted[:-1], out=first[1:])
    best[f_sorted[first]] = order[first]
    return best


__all__ = ["CameraEvidence", "N_POINTS", "ObsModelConfig", "ObservationModel", "PosturePrior",
           "Prediction", "best_per_finger"]


def load_default_prior() -> PosturePrior:
    """The shipped prior (common/data/posture_prior.json), fitted on a training seed."""
    from importlib import resources

    ref = resources.files("common") / "data" / "posture_prior.json"
    with resources.as_file(ref) as p:
        return PosturePrior.load(p)
