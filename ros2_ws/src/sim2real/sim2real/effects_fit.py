"""The residual model: the simulator's motor equations on logged data, linear in each effect's parameters.

Electrical channel (one row pair d, q per sample, encoder frame, quasi-static: the current loop settles
within a 10 ms sample, so each sample is a steady state of the dq equation):

    v = Rs i + Ls j we i + psi j we + sum_e  c_e * phi_e   (+ nuisance)

Mechanical channel (one row per window of N samples: the torque balance integrated exactly over the
window with the trapezoid kernel that the interval-average speeds imply):

    J (w[k+N] - w[k]) + sum_e c_e * Phi_e = kt * Int(iq)     (kt = 1.5 p psi from the electrical fit)

Each effect's regressors follow from the simulator's definition of the effect (bldc_sim.effects,
bldc_sim.simulate; tests/test_diagnosis.py checks the recovered values against the simulator):

  dead_time         applied voltage v_cmd - Vdt * Clarke(tanh(i_x / band)): regressor Clarke(tanh) e^{-j theta}
                    (phase currents from the 3-sample smoothed measured current), coefficient Vdt; band
                    from a short grid (a parameter of the fit)
  current_offset    measured = true + o (alpha-beta); the loop regulates the measured current, so the
                    voltage lacks Rs * o: regressors -Rs e^{-j theta} and -j Rs e^{-j theta}, coefficients o_a, o_b
  current_gain      measured = diag(ga, gb) true; only the differential part b = (1/ga - 1/gb)/2 is
                    identifiable (a common gain is the same as other Rs, Ls, J): regressor
                    (Rs - j we Ls) conj(i) e^{-2 j theta}
  input_delay       applied = command Td earlier: the rotor-frame voltage turns by -we Td (exact rotation,
                    Td found by a bounded 1-D search around the linear estimate j we v)
  angle_offset      encoder angle = true + delta: back-EMF in the encoder frame j we psi e^{-j delta};
                    regressor we psi (d axis), coefficient tan(delta) (psi takes the cos part)
  coulomb_friction  Tc tanh(w / 0.5 rad/s) in the torque balance
  viscous_friction  B w
  cogging           Tcog sin(P theta_m + phi) with P = cogging_periods; P theta_m = (P / p) theta_e; plus two
                    columns for the speed loop's current ripple at the cogging frequency, which the
                    100 Hz iq snapshots alias (without them the fitted phase is wrong)
  parameter_mismatch the calibration itself (Rs, Ls, psi, J against the nominal values)

Nuisance "current-loop noise reaction" (off unless the data asks for it): a drive whose current loop
sees measurement noise answers every sample's noise n with -kp n in its voltage command, which no
plant model can explain (the plant never saw n). Regressors: high-passed measured current on d and
q. The lab's drive shows it strongly (K ~ -5..-7 V/A); the simulator's does not (its noise is added
to the logs only). It is fitted in every model alike, never a candidate.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.optimize import minimize_scalar

from bldc_core.params import SimParams
from bldc_core.units import RPM_PER_RAD_S
from bldc_sim.effects import Effects

from .signals import Signals

NOMINAL = SimParams()
EFX = Effects()

ELECTRICAL = ("dead_time", "current_offset", "current_gain", "input_delay", "angle_offset")
MECHANICAL = ("coulomb_friction", "viscous_friction", "cogging")
CANDIDATES = ("parameter_mismatch",) + ELECTRICAL + MECHANICAL
#: flexible "anything structured" bases, one per channel: the yardstick for how much of the structured
#: residual an effect explains (not candidates)
GENERIC_EL, GENERIC_ME = "generic_current", "generic_speed"
EL_ALL = ELECTRICAL + (GENERIC_EL,)
ME_ALL = MECHANICAL + (GENERIC_ME,)
#: resolution floors of the robust scales (a noise-free simulator must not make them zero)
SCALE_FLOOR_EL_V = 1e-3
SCALE_FLOOR_ME_RAD_S = 1e-3
CHANNEL = {**{e: "current" for e in ELECTRICAL}, **{e: "speed" for e in MECHANICAL},
           "parameter_mismatch": "both", "none": "both"}
#: free parameters each effect adds (for the information criterion)
N_PARAMS = {"dead_time": 2, "current_offset": 2, "current_gain": 1, "input_delay": 1, "angle_offset": 1,
            "coulomb_friction": 1, "viscous_friction": 1, "cogging": 4}
DEAD_TIME_BANDS = (0.02, 0.05, 0.1, 0.2, 0.5)
DELAY_MAX_S = 2e-3
WINDOW = 10          # samples per torque-balance window (0.1 s at 100 Hz)
SUBSTEPS = 16        # quadrature points per sample interval in the window integrals


# ----------------------------------------------------------------------------------------------------
# electrical regressors (complex columns with real coefficients; rows d = real part, q = imaginary)

def hp(x, n=5):
    return x - (uniform_filter1d(x.real, n, mode="nearest") + 1j * uniform_filter1d(x.imag, n, mode="nearest"))


def dead_time_regressor(s: Signals, band: float):
    """Clarke(tanh(i_phase / band)) in the encoder frame. The phase currents come from the measured dq
    current smoothed over 3 samples: the dead-time voltage follows the true current's direction, which
    at the small currents of a steady run is buried in the sensor noise of a single sample."""
    i = uniform_filter1d(s.i.real, 3, mode="nearest") + 1j * uniform_filter1d(s.i.imag, 3, mode="nearest")
    i_ab = i * np.exp(1j * s.theta)
    ia = i_ab.real
    ib = -0.5 * ia + 0.8660254037844386 * i_ab.imag
    ic = -ia - ib
    ea, eb, ec = (np.tanh(x / band) for x in (ia, ib, ic))
    return ((2 * ea - eb - ec) / 3.0 + 1j * (eb - ec) / np.sqrt(3.0)) * np.exp(-1j * s.theta)


def electrical_columns(s: Signals, effect: str, rs: float, ls: float, psi: float, band: float | None = None):
    if effect == "dead_time":
        return [dead_time_regressor(s, band or DEAD_TIME_BANDS[0])]
    if effect == "current_offset":
        r = np.exp(-1j * s.theta)
        return [-rs * r, -1j * rs * r]
    if effect == "current_gain":
        return [(rs - 1j * s.we * ls) * np.conj(s.i) * np.exp(-2j * s.theta)]
    if effect == "angle_offset":
        return [(s.we * psi).astype(complex)]
    if effect == "input_delay":
        return []  # a rotation of the voltage, see _y_el
    if effect == GENERIC_EL:
        return generic_electrical(s)
    raise KeyError(effect)


def generic_electrical(s: Signals):
    """Smooth functions of speed and current and the low harmonics of the electrical angle, each with a
    complex coefficient (column and j * column), less the columns the calibration already has
    (j we is psi, we iq and we id are Ls)."""
    wn = s.we / 300.0
    iq = s.i.imag
    sg = np.tanh(iq / 0.05)
    e1, e2, e6 = np.exp(-1j * s.theta), np.exp(-2j * s.theta), np.exp(6j * s.theta)
    full = [wn ** 2, wn ** 3, sg, iq * np.abs(iq), wn * sg, e1, e2, np.conj(e2), e1 * wn,
            sg * e6, sg * np.conj(e6), np.conj(s.i) * e2]
    out = [wn.astype(complex)]          # d axis only: j we is the back-EMF
    for c in full:
        c = np.asarray(c, complex)
        out += [c, 1j * c]
    return out


def base_columns(s: Signals):
    return [s.i, 1j * s.we * s.i, 1j * s.we]


def noise_columns(s: Signals):
    h = hp(s.i)
    return [h.real.astype(complex), 1j * h.imag]


def _stack(cols, valid):
    if not cols:
        return np.zeros((2 * int(valid.sum()), 0))
    c = np.stack(cols, axis=1)[valid]
    return np.concatenate([c.real, c.imag], axis=0)


def _y_el(s: Signals, td: float):
    v = s.v if td == 0.0 else s.v * np.exp(-1j * s.we * td)
    return v


# ----------------------------------------------------------------------------------------------------
# mechanical windows

@dataclass
class MechWindows:
    k: np.ndarray        # window start samples
    dW: np.ndarray       # w_bar[k+N] - w_bar[k]  (rad/s)
    settled: np.ndarray  # no current step inside the window (where the gap is measured)
    I: dict              # name -> window integral (kernel-weighted) of iq, w, tanh(w/b), sin/cos(P theta_m)
    j_guess: float = NOMINAL.j_total_kgm2


def mech_windows(s: Signals, n_win: int = WINDOW, m: int = SUBSTEPS, cogging_periods: float = EFX.cogging_periods,
                 coulomb_band: float = EFX.coulomb_band_rad_s, ramp: int | None = None) -> MechWindows:
    """Window integrals of the torque balance. The window's edge speeds are averages over `ramp`
    intervals, w_R[k] = (theta[k+R] - theta[k]) / (R Ts p); then exactly
    J (w_R[k+N] - w_R[k]) = Int T(s) kernel(s) ds with a kernel rising over intervals k..k+R-1, flat to
    k+N, falling over k+N..k+N+R-1. Signals inside an interval: iq and w linear between the samples,
    the angle quadratic through both ends (16-point midpoint quadrature)."""
    p, ts = s.pole_pairs, s.ts
    R = int(ramp or s.meta.get("speed_ramp_samples", 1))
    n = len(s)
    dth = np.diff(s.theta_u)
    w_s = s.we / p                         # at the samples
    iq = s.i.imag
    tau = (np.arange(m) + 0.5) / m         # fraction of the interval
    # per interval j and quadrature point: linear iq, linear w, quadratic angle through both ends
    iq_q = iq[:-1, None] + (iq[1:] - iq[:-1])[:, None] * tau
    w_q = w_s[:-1, None] + (w_s[1:] - w_s[:-1])[:, None] * tau
    a = dth - s.we[:-1] * ts
    th_q = s.theta_u[:-1, None] + s.we[:-1, None] * ts * tau + a[:, None] * tau ** 2
    harm = cogging_periods / p
    quant = {"iq": iq_q, "w": w_q, "tanh": np.tanh(w_q / coulomb_band),
             "sin": np.sin(harm * th_q), "cos": np.cos(harm * th_q),
             # for the generic basis only
             "w2": w_q * np.abs(w_q) / 40.0, "sin1": np.sin(th_q), "cos1": np.cos(th_q)}
    # the speed loop answers the cogging ripple with a current ripple at the cogging frequency; the
    # 100 Hz snapshots of iq alias it, and their interpolation integrates it wrongly: two sample-based
    # columns (the snapshots' share of that ripple, interpolated like iq) absorb it
    for name, f in (("rip_s", np.sin), ("rip_c", np.cos)):
        x = f(harm * s.theta) / np.maximum(np.abs(s.we), 20.0)
        quant[name] = x[:-1, None] + (x[1:] - x[:-1])[:, None] * tau
    dt = ts / m
    last = n - 1 - (n_win + R - 1)          # the window's last interval is k+N+R-1 <= n-2
    k = np.arange(0, max(0, last))
    ok = np.ones(len(k), bool)
    bad = ~s.valid
    if bad.any():
        cb = np.r_[0, np.cumsum(bad)]
        ok = (cb[k + n_win + R + 1] - cb[k]) == 0
    k = k[ok]
    j_idx = np.arange(n - 1)
    out = {}
    for name, q in quant.items():
        i0 = q.sum(1) * dt
        iup = (q * tau).sum(1) * dt
        c0 = np.r_[0.0, np.cumsum(i0)]
        cj = np.r_[0.0, np.cumsum(j_idx * i0)]
        cu = np.r_[0.0, np.cumsum(iup)]
        # ramp up: sum_{m<R} ((j-k) i0_j + iup_j) / R over j = k..k+R-1
        up = ((cj[k + R] - cj[k]) - k * (c0[k + R] - c0[k]) + (cu[k + R] - cu[k])) / R
        # flat: j = k+R .. k+N-1
        flat = c0[k + n_win] - c0[k + R]
        # ramp down: sum ((R - (j-k-N)) i0_j - iup_j) / R over j = k+N .. k+N+R-1
        a0, a1 = k + n_win, k + n_win + R
        down = (R * (c0[a1] - c0[a0]) - ((cj[a1] - cj[a0]) - a0 * (c0[a1] - c0[a0])) - (cu[a1] - cu[a0])) / R
        out[name] = up + flat + down
    wR = (s.theta_u[R:] - s.theta_u[:-R]) / (R * ts * p)
    dW = wR[k + n_win] - wR[k]
    cjmp = np.r_[0, np.cumsum(s.jump)]
    settled = (cjmp[k + n_win + R] - cjmp[k]) == 0
    return MechWindows(k, dW, settled, out)


def mech_columns(mw: MechWindows, effect: str):
    if effect == "coulomb_friction":
        return [mw.I["tanh"]]
    if effect == "viscous_friction":
        return [mw.I["w"]]
    if effect == "cogging":
        return [mw.I["sin"], mw.I["cos"], mw.I["rip_s"], mw.I["rip_c"]]
    if effect == GENERIC_ME:
        return [mw.I[k] for k in ("w", "tanh", "w2", "sin", "cos", "rip_s", "rip_c", "sin1", "cos1")]
    raise KeyError(effect)


# ----------------------------------------------------------------------------------------------------
# fitted models

@dataclass
class Model:
    """Parameters of one candidate model: the calibrated base plus the effects' coefficients."""

    effects: tuple
    rs: float = NOMINAL.motor.rs_ohm
    ls: float = NOMINAL.motor.ls_h
    psi: float = NOMINAL.motor.psi_wb
    j: list = field(default_factory=list)          # one per recording
    noise_k: tuple = (0.0, 0.0)
    coef: dict = field(default_factory=dict)       # effect -> list of raw coefficients
    band: float = DEAD_TIME_BANDS[0]
    td: float = 0.0
    scale_el: float = float("nan")   # robust scale of the fit (V per component)
    scale_me: float = float("nan")   # (rad/s, impulse / nominal J)
    loss_el: float = float("nan")    # summed Huber loss at the problem's scale
    loss_me: float = float("nan")

    def physical(self) -> dict:
        """The fitted effects in the simulator's units (bldc_sim.effects.Effects fields)."""
        out = {}
        for e in self.effects:
            c = self.coef.get(e, [])
            if e == "dead_time":
                out[e] = {"dead_time_v": c[0], "dead_time_band_a": self.band}
            elif e == "current_offset":
                out[e] = {"current_offset_alpha_a": c[0], "current_offset_beta_a": c[1]}
            elif e == "current_gain":
                b = float(np.clip(c[0], -0.5, 0.5))
                out[e] = {"current_gain_alpha": 1.0 / (1.0 + b), "current_gain_beta": 1.0 / (1.0 - b)}
            elif e == "input_delay":
                out[e] = {"input_delay_s": self.td}
            elif e == "angle_offset":
                out[e] = {"angle_offset_rad": float(np.arctan(c[0]))}
            elif e == "coulomb_friction":
                out[e] = {"coulomb_nm": c[0]}
            elif e == "viscous_friction":
                out[e] = {"viscous_nms": c[0]}
            elif e == "cogging":
                # Tcog sin(x + phi) = Tcog cos(phi) sin x + Tcog sin(phi) cos x
                out[e] = {"cogging_nm": float(np.hypot(c[0], c[1])), "cogging_phase_rad": float(np.arctan2(c[1], c[0]))}
        return {e: {k: float(v) for k, v in d.items()} for e, d in out.items()}

    def base(self) -> dict:
        return {"rs_ohm": self.rs, "ls_h": self.ls, "psi_wb": self.psi, "j_kgm2": [float(x) for x in self.j]}

    def plausible(self, e: str) -> bool:
        """Signs the physics allows (a dead-time that adds voltage, a negative delay... are not the effect)."""
        c = self.coef.get(e, [0.0])
        if e == "dead_time":
            return c[0] > 0
        if e == "input_delay":
            return self.td > 0
        if e in ("coulomb_friction", "viscous_friction"):
            return c[0] > 0
        return True


@dataclass
class Residuals:
    e_v: list            # complex voltage residual per recording (valid samples; NaN elsewhere)
    e_i: list            # equivalent current residual (A), encoder dq frame
    e_w: list            # speed residual per window (rpm)
    win: list            # MechWindows per recording
    e_i_ab: list         # equivalent current residual turned to the stationary frame
    settled: list        # per recording: settled samples (electrical)
    settled_w: list      # per recording: settled windows (mechanical)
    rss_el: float
    rss_me: float
    n_el: int
    n_me: int
    #: closed-loop (reference-through-controller) q-current residual per recording, measured - simulated
    #: iq at the samples (A, NaN on excluded samples); None where it was not replayed (closed_loop.py)
    e_loop: list | None = None
    #: its stiff-controller ("speed-locked") limit: the torque-balance residual of each window in
    #: amperes of q current, (kt Int iq - B Int w - J dW - sum c Phi) / (kt_ref N Ts)
    e_lock: list | None = None


def _lstsq(A, y):
    if A.shape[1] == 0:
        return np.zeros(0)
    x, *_ = np.linalg.lstsq(A, y, rcond=None)
    return x


HUBER_C = 1.345


def huber_rho(r, scale):
    """Huber loss of residual magnitudes r at the given scale (quadratic inside c*scale)."""
    a = np.abs(r) / scale
    return np.where(a <= HUBER_C, 0.5 * a ** 2, HUBER_C * a - 0.5 * HUBER_C ** 2)


def robust_scale(r, complex_pairs: bool = False):
    """Scale from the median: sigma of a real residual, per-component sigma of a complex one."""
    r = np.asarray(r)
    if complex_pairs:
        return float(np.sqrt(np.median(np.abs(r) ** 2) / (2 * np.log(2.0)))) + 1e-12
    return 1.4826 * float(np.median(np.abs(r))) + 1e-12


def robust_solve(A, y, scale=None, pair: int | None = None, iters: int = 8):
    """Huber M-estimate by iteratively reweighted least squares. pair=n: rows i and n+i are the d and
    q parts of one sample (one weight). scale=None: re-estimated from the median each iteration.
    Returns x, the residual magnitudes per sample, the scale used and the summed loss."""
    x = _lstsq(A, y)
    for _ in range(iters):
        r = y - A @ x
        mag = np.hypot(r[:pair], r[pair:]) if pair else np.abs(r)
        sc = scale if scale is not None else robust_scale(r[:pair] + 1j * r[pair:] if pair else r, bool(pair))
        w = np.minimum(1.0, HUBER_C * sc / np.maximum(mag, 1e-15))
        if pair:
            w = np.r_[w, w]
        sw = np.sqrt(w)
        x_new = _lstsq(A * sw[:, None], y * sw)
        if np.allclose(x_new, x, rtol=1e-6, atol=1e-12):
            x = x_new
            break
        x = x_new
    r = y - A @ x
    mag = np.hypot(r[:pair], r[pair:]) if pair else np.abs(r)
    sc = scale if scale is not None else robust_scale(r[:pair] + 1j * r[pair:] if pair else r, bool(pair))
    return x, mag, sc, float(huber_rho(mag, sc).sum())


class Problem:
    """Fitting recordings with their cached regressors."""

    def __init__(self, sigs: list[Signals], noise: bool = False):
        self.sigs = list(sigs)
        self.noise = noise
        self.mw = [mech_windows(s) for s in self.sigs]
        self.scale_el = None   # robust scales fixed by the baseline fit (set_scales); None = re-estimate
        self.scale_me = None
        self.z_ref = None      # (Rs, Ls) turning every model's voltage residual into current (the baseline's)
        self.j_ref = None      # J per recording turning every model's impulse residual into speed (the baseline's)
        self.psi_ref = None    # psi turning every model's impulse residual into q current (the baseline's)
        self.loop_cache = {}   # id(model) -> closed-loop iq residual per recording (closed_loop.attach)
        self.base_model = None
        self.loop_models = {}

    def set_scales(self):
        """Fix the robust scales at the calibrated baseline's, so every candidate's loss is comparable."""
        self.scale_el = self.scale_me = None
        m = self.fit(())
        self.z_ref = (m.rs, m.ls)
        self.j_ref = list(m.j)
        self.psi_ref = m.psi
        self.base_model = m    # the calibrated baseline (closed_loop.py times the reference steps with it)
        self.scale_el = max(m.scale_el, SCALE_FLOOR_EL_V)
        self.scale_me = max(m.scale_me, SCALE_FLOOR_ME_RAD_S)
        return m

    # --- electrical -----------------------------------------------------------------------------
    def _el_design(self, effects, rs, ls, psi, band, td, frozen: Model | None):
        """Stacked design over recordings: columns [base(3), noise(0/2), effects...], y."""
        A_all, y_all = [], []
        for s in self.sigs:
            y = _y_el(s, td)
            cols = base_columns(s) + (noise_columns(s) if self.noise else [])
            eff_cols = []
            for e in effects:
                if e in EL_ALL:
                    ce = electrical_columns(s, e, rs, ls, psi, band)
                    if frozen is not None and e in frozen.coef and e != "input_delay":
                        y = y - sum(c * float(x) for c, x in zip(ce, frozen.coef[e]))
                    else:
                        eff_cols += ce
            A_all.append(_stack(cols + eff_cols, s.valid))
            yv = y[s.valid]
            y_all.append(np.r_[yv.real, yv.imag])
        return np.concatenate(A_all), np.concatenate(y_all)

    def _el_solve(self, effects, frozen, band, td, ref):
        rs, ls, psi = ref
        A, y = self._el_design(effects, rs, ls, psi, band, td, frozen)
        x, _, sc, loss = robust_solve(A, y, self.scale_el, pair=len(y) // 2)
        self._last_scale_el = sc
        return x, loss

    def fit_electrical(self, m: Model, frozen: Model | None = None):
        """Base (+ nuisance) and the electrical effects of m.effects (or frozen ones)."""
        el = [e for e in m.effects if e in EL_ALL]
        free = [e for e in el if frozen is None or e not in frozen.coef]
        bands = DEAD_TIME_BANDS if "dead_time" in free else ((frozen.band if frozen else m.band),)
        delay_free = "input_delay" in free
        td_fixed = frozen.td if (frozen is not None and "input_delay" in el) else 0.0
        ref0 = (NOMINAL.motor.rs_ohm, NOMINAL.motor.ls_h, NOMINAL.motor.psi_wb) if frozen is None \
            else (frozen.rs, frozen.ls, frozen.psi)
        best = None
        for band in bands:
            ref = ref0
            for _ in range(2):  # the offset/gain regressors use Rs, Ls: refresh them once
                if delay_free:
                    td_lin = self._delay_linear(el, frozen, band, ref)
                    lo, hi = -DELAY_MAX_S, DELAY_MAX_S
                    c = float(np.clip(td_lin, lo, hi))
                    res = minimize_scalar(lambda td: self._el_solve(el, frozen, band, td, ref)[1],
                                          bounds=(max(lo, c - 3e-4), min(hi, c + 3e-4)), method="bounded",
                                          options={"xatol": 1e-7})
                    td = float(res.x)
                else:
                    td = td_fixed
                x, rss = self._el_solve(el, frozen, band, td, ref)
                ref = (x[0], x[1], x[2])
            if best is None or rss < best[1]:
                best = (x, rss, band, td)
        x, rss, band, td = best
        m.loss_el = rss
        m.scale_el = self._last_scale_el if self.scale_el is None else self.scale_el
        m.rs, m.ls, m.psi = float(x[0]), float(x[1]), float(x[2])
        o = 3
        if self.noise:
            m.noise_k = (float(x[3]), float(x[4]))
            o = 5
        m.band, m.td = band, td
        for e in el:
            if frozen is not None and e in frozen.coef:
                m.coef[e] = list(frozen.coef[e])
                continue
            k = len(electrical_columns(self.sigs[0], e, 1.0, 1.0, 1.0, band))
            m.coef[e] = [float(v) for v in x[o:o + k]]
            o += k
        if "input_delay" in el:
            m.coef["input_delay"] = [td]
        return m

    def _delay_linear(self, el, frozen, band, ref):
        """Linear estimate of the delay: add j we v as a column."""
        rs, ls, psi = ref
        A, y = self._el_design([e for e in el if e != "input_delay"], rs, ls, psi, band, 0.0, frozen)
        cols = []
        for s in self.sigs:
            c = (1j * s.we * s.v)[s.valid]
            cols.append(np.r_[c.real, c.imag])
        A = np.c_[A, np.concatenate(cols)]
        x, *_ = robust_solve(A, y, self.scale_el, pair=len(y) // 2)
        return float(x[-1])

    def el_residual(self, m: Model):
        """Complex voltage residual per recording (NaN on excluded samples)."""
        out = []
        for s in self.sigs:
            y = _y_el(s, m.td if "input_delay" in m.effects else 0.0)
            pred = m.rs * s.i + m.ls * 1j * s.we * s.i + m.psi * 1j * s.we
            if self.noise:
                nc = noise_columns(s)
                pred = pred + m.noise_k[0] * nc[0] + m.noise_k[1] * nc[1]
            for e in m.effects:
                if e in EL_ALL and e != "input_delay":
                    for c, x in zip(electrical_columns(s, e, m.rs, m.ls, m.psi, m.band), m.coef[e]):
                        pred = pred + x * c
            r = np.where(s.valid, y - pred, np.nan + 0j)
            out.append(r)
        return out

    # --- mechanical -----------------------------------------------------------------------------
    def fit_mechanical(self, m: Model, frozen: Model | None = None, b_nom: float = NOMINAL.motor.bm_nms):
        me = [e for e in m.effects if e in ME_ALL]
        kt = 1.5 * self.sigs[0].pole_pairs * m.psi
        nrec = len(self.sigs)
        A_all, y_all = [], []
        for r, mw in enumerate(self.mw):
            y = kt * mw.I["iq"] - b_nom * mw.I["w"]
            jcols = np.zeros((len(mw.k), nrec))
            jcols[:, r] = mw.dW
            cols = []
            for e in me:
                ce = mech_columns(mw, e)
                if frozen is not None and e in frozen.coef:
                    y = y - sum(c * x for c, x in zip(ce, frozen.coef[e]))
                else:
                    cols += ce
            A_all.append(np.c_[jcols, np.array(cols).T] if cols else jcols)
            y_all.append(y)
        A, y = np.concatenate(A_all), np.concatenate(y_all)
        if len(y) > A.shape[1]:
            # scale the impulse rows to speed units (rad/s) with the nominal J so the scale is readable
            x, _, sc, loss = robust_solve(A / NOMINAL.j_total_kgm2, y / NOMINAL.j_total_kgm2, self.scale_me)
        else:
            x, sc, loss = np.zeros(A.shape[1]), 1.0, 0.0
        m.scale_me, m.loss_me = sc, loss
        m.j = [float(v) if v > 0 else NOMINAL.j_total_kgm2 for v in x[:nrec]]
        o = nrec
        for e in me:
            if frozen is not None and e in frozen.coef:
                m.coef[e] = list(frozen.coef[e])
                continue
            k = len(mech_columns(self.mw[0], e))
            m.coef[e] = [float(v) for v in x[o:o + k]]
            o += k
        return m

    def me_residual(self, m: Model, b_nom: float = NOMINAL.motor.bm_nms):
        kt = 1.5 * self.sigs[0].pole_pairs * m.psi
        out = []
        for r, mw in enumerate(self.mw):
            j = m.j[r] if r < len(m.j) else NOMINAL.j_total_kgm2
            jr = self.j_ref[r] if self.j_ref is not None else j
            pred = j * mw.dW
            for e in m.effects:
                if e in ME_ALL:
                    for c, x in zip(mech_columns(mw, e), m.coef[e]):
                        pred = pred + x * c
            res = (kt * mw.I["iq"] - b_nom * mw.I["w"] - pred) / jr * RPM_PER_RAD_S
            out.append(res)
        return out

    # --- both -----------------------------------------------------------------------------------
    def fit(self, effects=(), frozen: Model | None = None) -> Model:
        m = Model(tuple(effects))
        self.fit_electrical(m, frozen)
        self.fit_mechanical(m, frozen)
        return m

    def nominal(self) -> Model:
        """Nothing calibrated: the nominal motor and load (only the nuisance, if on, is fitted)."""
        m = Model((), j=[NOMINAL.j_total_kgm2] * len(self.sigs))
        if self.noise:
            A, y = self._el_design([], m.rs, m.ls, m.psi, m.band, 0.0, None)
            yy = y - A[:, :3] @ np.array([m.rs, m.ls, m.psi])
            k = _lstsq(A[:, 3:5], yy)
            m.noise_k = (float(k[0]), float(k[1]))
        return m

    def residuals(self, m: Model) -> Residuals:
        ev = self.el_residual(m)
        ei = []
        rs, ls = self.z_ref if self.z_ref is not None else (m.rs, m.ls)
        for s, e in zip(self.sigs, ev):
            z = rs + 1j * s.we * ls
            ei.append(-e / z)
        ew = self.me_residual(m)
        eab = [e * np.exp(1j * s.theta) for s, e in zip(self.sigs, ei)]
        kt_ref = 1.5 * self.sigs[0].pole_pairs * (self.psi_ref if self.psi_ref is not None else m.psi)
        elock = []
        for r, (s, e) in enumerate(zip(self.sigs, ew)):
            jr = self.j_ref[r] if self.j_ref is not None else (m.j[r] if r < len(m.j) else NOMINAL.j_total_kgm2)
            elock.append(e / RPM_PER_RAD_S * jr / (kt_ref * WINDOW * s.ts))
        eloop = self.loop_cache.get(id(m))
        n_el = int(sum(np.isfinite(e.real).sum() for e in ev))
        rss_el = float(sum(np.nansum(np.abs(e) ** 2) for e in ev))
        n_me = int(sum(len(e) for e in ew))
        rss_me = float(sum(np.sum(e ** 2) for e in ew))
        return Residuals(ev, ei, ew, self.mw, eab, [s.settled for s in self.sigs], [w.settled for w in self.mw], rss_el, rss_me,
                         n_el, n_me, e_loop=eloop, e_lock=elock)


def gap_of(res: Residuals) -> dict:
    """Gaps of a model on its recordings: RMS over the settled samples / windows (not next to a current
    step, where the 100 Hz snapshots of voltage and current belong to different states); `*_all`: RMS
    over every used sample (steps included). Current: the equivalent current residual
    -e_v / (Rs + j we Ls), |.| and per component in the encoder dq frame and the stationary frame;
    voltage: the equation residual; speed: the torque balance over 0.1 s windows, in rpm.

    Closed loop (the mechanical part of the current residual): `iq_loop_a` = RMS over the settled
    samples of measured - simulated q current in the closed-loop replay of the recorded reference
    (closed_loop.py; None where not replayed); `current_model_a` = sqrt(current_a^2 + iq_loop_a^2),
    the current residual of the whole plant model over the same samples (electrical part from the
    voltage replay, mechanical part from the closed-loop replay); `iq_locked_a` = the stiff-controller
    limit of the closed-loop residual: the torque-balance residual of the settled windows in amperes
    (J dw_residual / (kt N Ts), kt of the calibrated baseline)."""
    def cat(lst, masks=None):
        if not lst:
            return np.zeros(0, complex)
        if masks is None:
            return np.concatenate([e[np.isfinite(e.real)] for e in lst])
        return np.concatenate([e[m & np.isfinite(e.real)] for e, m in zip(lst, masks)])
    ei, ev, eab = cat(res.e_i, res.settled), cat(res.e_v, res.settled), cat(res.e_i_ab, res.settled)
    ew = np.concatenate([e[m] for e, m in zip(res.e_w, res.settled_w)]) if res.e_w else np.zeros(0)
    ei_all = cat(res.e_i)
    ew_all = np.concatenate(res.e_w) if res.e_w else np.zeros(0)

    def rms(x):
        return float(np.sqrt(np.mean(np.abs(x) ** 2))) if len(x) else float("nan")
    elock = np.concatenate([e[m] for e, m in zip(res.e_lock, res.settled_w)]) if res.e_lock else np.zeros(0)
    iq_loop = None
    if res.e_loop is not None and all(e is not None for e in res.e_loop):
        el = np.concatenate([e[m & np.isfinite(e)] for e, m in zip(res.e_loop, res.settled)])
        iq_loop = rms(el)
    cur = rms(ei)
    return {"current_a": cur, "speed_rpm": rms(ew), "voltage_v": rms(ev),
            "id_a": rms(ei.real), "iq_a": rms(ei.imag), "ialpha_a": rms(eab.real), "ibeta_a": rms(eab.imag),
            "current_all_a": rms(ei_all), "speed_all_rpm": rms(ew_all),
            "n_samples": int(len(ei)), "n_windows": int(len(ew)),
            "iq_loop_a": iq_loop, "current_model_a": float(np.hypot(cur, iq_loop)) if iq_loop is not None else None,
            "iq_locked_a": rms(elock)}
