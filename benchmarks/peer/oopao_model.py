"""The cao-sweep configuration built from OOPAO objects (the peer code; PyPI ``oopao``).

Everything that makes the adaptive optics -- atmosphere, deformable mirrors and their
influence functions, KL bases, the Shack-Hartmann and pyramid models, interaction matrices
and reconstructors -- is OOPAO's own.  What is taken from cao-sweep, so that the two codes
answer the same question, is the *configuration* (geometry, photometry, gains, delays, run
length; ``docs/VALIDATION.md`` lists every setting) and the *measurement of the answer*:
the pupil mask (OOPAO's pupil is replaced by ours, pixel for pixel), the photon count per
subaperture and frame (OOPAO's source flux is set so that its detectors receive our
count), and the science camera and contrast definition (our ``ScienceCamera`` and
``contrast_curve`` applied to OOPAO's residual OPD).

The two-stage multi-rate loop is written here (OOPAO has no cascade loop with a T1-averaged
stage-1 input): the turbulence advances at F2; stage 1 measures the mean of the n = F2/F1
stage-1 residuals of its frame; stage 2 measures the CAO residual at every step; both are
integrators whose command acts ``delay_frames`` frames after the frame it was measured in
(the timing of docs/ARCHITECTURE.md, re-implemented, not imported).

Run it through ``benchmarks/peer/compare.py`` (``make peer``).
"""

from __future__ import annotations

import contextlib
import io
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp


@contextlib.contextmanager
def quiet():
    """OOPAO prints its property tables on every object; keep the comparison readable."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def r0_at_500nm(r0_550_m: float) -> float:
    """OOPAO defines r0 at 500 nm; ours is at 550 nm: r0 scales as lambda^(6/5)."""
    return r0_550_m * (500.0 / 550.0) ** 1.2


class SparseDM:
    """An OOPAO DeformableMirror whose surface is computed from its own influence functions
    (``dm.modes``, dense) held as a sparse matrix: entries below 1e-6 of the peak dropped
    (a Gaussian influence function with 20 % coupling is below 1e-6 beyond 2.6 pitches).
    Speed only; surfaces agree with ``dm.OPD`` to < 1e-6 relative (checked at build)."""

    def __init__(self, dm, shape):
        m = np.asarray(dm.modes)
        keep = np.abs(m) > 1e-6 * np.abs(m).max()
        self.matrix = sp.csr_matrix(np.where(keep, m, 0.0))
        self.shape = shape
        self.n_valid = m.shape[1]
        test = np.random.default_rng(0).normal(size=self.n_valid) * 1e-8
        dm.coefs = test
        ref = np.asarray(dm.OPD)
        err = np.abs(self.surface(test) - ref).max() / np.abs(ref).max()
        dm.coefs = 0
        if err > 1e-5:
            raise RuntimeError(f"sparse DM surface differs from OOPAO's by {err:.1e}")

    def surface(self, coefs):
        return (self.matrix @ coefs).reshape(self.shape)


@dataclass
class PeerStage:
    tel: object
    src: object
    dm: object
    surf: SparseDM
    wfs: object
    m2c: np.ndarray              # (n_act, n_modes)
    reconstructor: np.ndarray    # (n_modes, n_signal)
    photons_per_subap_frame: float
    interaction_all: np.ndarray | None = None   # (n_signal, n_kl) every KL mode

    def set_noise(self, noisy: bool, ron_e: float) -> None:
        """OOPAO's detector noise of this stage: photon + read noise ``ron_e`` [e-], or
        none."""
        self.wfs.cam.photonNoise = bool(noisy)
        self.wfs.cam.readoutNoise = ron_e if noisy else 0.0

    def measure_fn(self, ron_e: float):
        """``measure(opd2d, noisy)``: this stage's WFS signal of an OPD map [m], with or
        without its detector noise."""
        def measure(opd2d, noisy):
            self.set_noise(noisy, ron_e)
            return _measure(self.src, self.tel, self.wfs, opd2d)
        return measure

    def mode_surfaces(self, mask: np.ndarray) -> np.ndarray:
        """The DM surface of each controlled mode at the pupil pixels ``mask`` (columns)."""
        return np.column_stack([self.surf.matrix @ self.m2c[:, i]
                                for i in range(self.m2c.shape[1])])[mask.ravel()]


def _measure(src, tel, wfs, opd_map):
    """WFS signal of an arbitrary OPD map (OOPAO's source reset, then its WFS)."""
    src ** tel
    src.OPD_no_pupil = opd_map.copy()
    src.OPD = opd_map * tel.pupil
    with quiet():                  # the SH's per-frame "light is wrapping" warning
        src * wfs
    return np.asarray(wfs.signal, dtype=np.float64)


def _frame_photons_per_subap(wfs, n_subap: int, kind: str) -> float:
    """Photo-electrons per full subaperture and frame on OOPAO's own noise-free detector
    frame: SH, the brightest lenslet's spot; pyramid, the four pupil images' total flux
    divided by the pupil area in subapertures."""
    frame = np.asarray(wfs.cam.frame, dtype=np.float64)
    if kind == "sh":
        p = frame.shape[0] // n_subap
        return float(frame.reshape(n_subap, p, n_subap, p).sum(axis=(1, 3)).max())
    tel = wfs.telescope
    area_subaps = tel.pupil.sum() / (tel.resolution / n_subap) ** 2
    return float(frame.sum() / area_subaps)


def _cache_path(cache_dir: Path, name: str, doc: dict) -> Path:
    import hashlib
    import json

    h = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:12]
    return cache_dir / f"oopao-{name}-{h}.npz"


#: OOPAO's KL basis diagonalises the phase covariance over the pupil pixels: a dense
#: (n_pixels x n_pixels) matrix, 10 GB at our 216 px.  It is computed on a pupil sampled
#: this many times coarser; the result is a matrix in actuator space (modes -> commands),
#: and OOPAO selects the valid actuators by radius alone, so the same commands drive the
#: full-resolution DM.  (The DM's influence functions are resampled, the basis barely.)
KL_BINNING = 2


def kl_commands(cfg, st, diameter_m: float) -> np.ndarray:
    """OOPAO's KL basis (piston removed, (n_act_valid, n_kl)) of the DM of stage ``st``,
    computed on the pupil binned by ``KL_BINNING`` with an atmosphere of ``cfg``."""
    from OOPAO.calibration.compute_KL_modal_basis import compute_KL_basis
    from OOPAO.DeformableMirror import DeformableMirror
    from OOPAO.Telescope import Telescope

    from caosweep.optics.pupil import make_pupil

    t = cfg.telescope
    n = t.pupil_px // KL_BINNING
    with quiet():
        tel = Telescope(resolution=n, diameter=diameter_m, samplingTime=cfg.step_s,
                        centralObstruction=t.obstruction_m / t.diameter_m)
        tel.pupil = make_pupil(t.diameter_m, t.obstruction_m, n).mask.astype(float)
        atm, _ = build_atmosphere(cfg, tel, 0)
        dm = DeformableMirror(tel, nSubap=st.n_act - 1, mechCoupling=st.dm_coupling)
        return np.asarray(compute_KL_basis(tel, atm, dm))


def build_stage(cfg, stage: int, pupil, cache_dir: Path,
                push_pull_rad: float, photons: float,
                reconstructor: str = "controlled",
                pyramid_edge_px: int | None = None) -> PeerStage:
    """One stage from OOPAO objects on our pupil: telescope at the stage's frame rate,
    source with our photon count, DM (Gaussian influence functions, our coupling), OOPAO's
    KL basis, WFS, interaction matrix of every KL mode (push-pull ``push_pull_rad`` RMS at
    the WFS wavelength) and a least-squares reconstructor: of the controlled modes alone
    (``reconstructor="controlled"``, OOPAO's usual practice) or on every mode, keeping the
    controlled rows (``"all"``, cao-sweep's method)."""
    from OOPAO.calibration.CalibrationVault import CalibrationVault
    from OOPAO.calibration.InteractionMatrix import InteractionMatrix
    from OOPAO.DeformableMirror import DeformableMirror
    from OOPAO.Pyramid import Pyramid
    from OOPAO.ShackHartmann import ShackHartmann
    from OOPAO.Source import Source
    from OOPAO.Telescope import Telescope

    from caosweep.config import BANDS_M

    st = cfg.stage(stage)
    tel_cfg = cfg.telescope
    band = cfg.beam.band(stage)
    n = tel_cfg.pupil_px
    with quiet():
        tel = Telescope(resolution=n, diameter=tel_cfg.diameter_m,
                        samplingTime=1.0 / st.rate_hz,
                        centralObstruction=tel_cfg.obstruction_m / tel_cfg.diameter_m)
        tel.pupil = pupil.mask.astype(float)
        src = Source(band, 0.0)
        if abs(src.wavelength - BANDS_M[band][0]) > 1e-9:
            raise RuntimeError(f"OOPAO band {band} at {src.wavelength} m, ours "
                               f"{BANDS_M[band][0]} m")
        d = tel_cfg.diameter_m / st.n_subap
        src.nPhoton = photons / (tel.samplingTime * d * d)
        src * tel
        dm = DeformableMirror(tel, nSubap=st.n_act - 1, mechCoupling=st.dm_coupling)
        if st.wfs == "shack-hartmann":
            wfs = ShackHartmann(nSubap=st.n_subap, telescope=tel,
                                lightRatio=st.min_illumination,
                                shannon_sampling=st.sh.nyquist == 2.0)
            kind = "sh"
        else:
            wfs = Pyramid(nSubap=st.n_subap, telescope=tel, modulation=0.0,
                          lightRatio=st.min_illumination,
                          n_pix_separation=st.pyramid.gap_px / (n / st.n_subap),
                          n_pix_edge=pyramid_edge_px, psfCentering=True)
            kind = "pyr"
    surf = SparseDM(dm, (n, n))
    doc = {"stage": stage, "n": n, "n_act": st.n_act, "coupling": st.dm_coupling,
           "n_modes": st.n_modes, "wfs": st.wfs, "n_subap": st.n_subap, "band": band,
           "gap": getattr(st.pyramid, "gap_px", None), "push_pull": push_pull_rad,
           "min_illum": st.min_illumination, "L0": cfg.atmosphere.L0_m,
           "kl_binning": KL_BINNING, "v": 3}
    if pyramid_edge_px is not None and st.wfs == "pyramid":
        doc["edge"] = pyramid_edge_px
    path = _cache_path(cache_dir, f"stage{stage}", doc)
    if path.exists():
        with np.load(path, allow_pickle=False) as z:
            m2c_all, D_all = z["m2c"], z["D"]
    else:
        t0 = time.perf_counter()
        m2c_all = kl_commands(cfg, st, tel_cfg.diameter_m)
        if m2c_all.shape[0] != dm.nValidAct:
            raise RuntimeError("KL basis on the binned pupil has another actuator set")
        # push-pull amplitude: push_pull_rad RMS at the WFS wavelength per mode
        rms = np.array([surf.surface(m2c_all[:, i])[pupil.mask].std()
                        for i in range(m2c_all.shape[1])])
        m2c_all = m2c_all / rms[None, :]         # unit-RMS (1 m) modes, like ours
        stroke = push_pull_rad * src.wavelength / (2 * np.pi)
        with quiet():
            calib = InteractionMatrix(ngs=src, tel=tel, dm=dm, wfs=wfs, M2C=m2c_all,
                                      stroke=stroke, nMeasurements=25, noise="off",
                                      invert=False, single_pass=False)
        D_all = np.asarray(calib.D)
        cache_dir.mkdir(parents=True, exist_ok=True)
        np.savez(path, m2c=m2c_all, D=D_all)
        print(f"  peer stage {stage}: KL basis ({m2c_all.shape[1]} modes) and interaction "
              f"matrix {time.perf_counter() - t0:.0f} s (cached in {path})", flush=True)
    nm = st.n_modes
    m2c = m2c_all[:, :nm]
    if reconstructor == "controlled":
        # OOPAO's usual practice: invert the interaction matrix of the controlled modes
        with quiet():
            R = np.asarray(CalibrationVault(D_all[:, :nm], nTrunc=0, invert=True).M)
    elif reconstructor == "all":
        # ours: invert on every KL mode, keep the rows of the controlled ones
        R = np.linalg.pinv(D_all, rcond=1e-3)[:nm]
    else:
        raise ValueError(f"reconstructor: 'controlled' or 'all', got {reconstructor!r}")
    # the noise-free frame of a flat wavefront for the photon count
    _measure(src, tel, wfs, np.zeros((n, n)))
    ph = _frame_photons_per_subap(wfs, st.n_subap, kind)
    return PeerStage(tel=tel, src=src, dm=dm, surf=surf, wfs=wfs, m2c=m2c,
                     reconstructor=R, photons_per_subap_frame=ph, interaction_all=D_all)


class DelayedIntegrator:
    """c_k = c_(k-1) - g m_k; the command applied in frame k is c_(k-d)."""

    def __init__(self, n: int, gain: float, delay: int):
        self.gain = gain
        self.state = np.zeros(n)
        self.pipe = deque([np.zeros(n) for _ in range(delay)])

    def step(self, m):
        self.state = self.state - self.gain * m
        self.pipe.popleft()
        self.pipe.append(self.state.copy())
        return self.pipe[0]


def build_atmosphere(cfg, tel, seed: int):
    from OOPAO.Atmosphere import Atmosphere
    from OOPAO.Source import Source

    a = cfg.atmosphere
    frac = np.asarray(a.fractional_r0, float)
    with quiet():
        src = Source("I", 0.0)
        src * tel
        atm = Atmosphere(telescope=tel, src=src, r0=r0_at_500nm(a.r0_m), L0=a.L0_m,
                         windSpeed=[float(v) * a.wind_scale for v in a.wind_speed_mps],
                         fractionalR0=list(frac / frac.sum()),
                         windDirection=[float(v) for v in a.wind_direction_deg],
                         altitude=[float(v) for v in a.altitude_m])
        atm.initializeAtmosphere(tel)
        atm.generateNewPhaseScreen(seed)
    return atm, src


def run_peer(cfg, cache_dir: Path, noise: bool = True, seed: int = 1,
             progress: bool = True, reconstructor: str = "controlled",
             pyramid_edge_px: int | None = None) -> dict:
    """Run the peer model of ``cfg`` (stages, duration, burn-in, gains, photometry from the
    configuration) and return WFE per stage [nm], the contrast curve, the photon counts
    and the wall time per simulated ms."""
    from caosweep.engine.calibration import PUSH_PULL_RAD
    from caosweep.optics.photometry import photons_per_subap_frame
    from caosweep.optics.pupil import make_pupil
    from caosweep.optics.science import contrast_curve, make_science_camera

    t_build = time.perf_counter()
    with quiet():
        import OOPAO  # noqa: F401  (its banner)
    tel_cfg = cfg.telescope
    pupil = make_pupil(tel_cfg.diameter_m, tel_cfg.obstruction_m, tel_cfg.pupil_px)
    mask = pupil.mask
    n = pupil.n
    two = cfg.run.stages == 2
    ph1, ph2 = photons_per_subap_frame(cfg, 1), photons_per_subap_frame(cfg, 2)
    # the atmosphere advances at F2 on a telescope of its own (no WFS attached)
    from OOPAO.Telescope import Telescope
    with quiet():
        atm_tel = Telescope(resolution=n, diameter=tel_cfg.diameter_m,
                            samplingTime=cfg.step_s,
                            centralObstruction=tel_cfg.obstruction_m / tel_cfg.diameter_m)
        atm_tel.pupil = mask.astype(float)
    atm, atm_src = build_atmosphere(cfg, atm_tel, seed)
    s1 = build_stage(cfg, 1, pupil, cache_dir, PUSH_PULL_RAD, ph1, reconstructor)
    s2 = build_stage(cfg, 2, pupil, cache_dir, PUSH_PULL_RAD, ph2,
                     reconstructor, pyramid_edge_px) \
        if two else None
    for s, st in ((s1, cfg.stage1), (s2, cfg.stage2)):
        if s is not None:
            s.set_noise(noise, st.ron_e)
    cam = make_science_camera(pupil, cfg.science.wavelength_m,
                              cfg.science.sampling_px_per_lambda_d,
                              cfg.science.field_lambda_d)
    t_build = time.perf_counter() - t_build
    n_sub = cfg.rate_ratio
    n_steps = int(round(cfg.run.duration_s / cfg.step_s))
    n_steps -= n_steps % n_sub
    burn = int(round(cfg.run.burn_in_s / cfg.step_s))
    ctl1 = DelayedIntegrator(s1.m2c.shape[1], cfg.stage1.gain, cfg.stage1.delay_frames)
    ctl2 = DelayedIntegrator(s2.m2c.shape[1], cfg.stage2.gain, cfg.stage2.delay_frames) \
        if two else None
    dm1 = np.zeros((n, n))
    dm2 = np.zeros((n, n))
    acc = np.zeros((n, n))
    w0, w1, w2 = (np.zeros(n_steps) for _ in range(3))
    psf_sum = coro_sum = None
    n_psf = 0
    t0 = time.perf_counter()
    for k in range(n_steps):
        atm.update()
        atm_src ** atm
        phi = np.asarray(atm_src.OPD_no_pupil, dtype=np.float64)
        w0[k] = phi[mask].std()
        r1 = phi + dm1
        w1[k] = r1[mask].std()
        acc += r1
        final = r1
        if two:
            r2 = r1 + dm2
            w2[k] = r2[mask].std()
            final = r2
            sig = _measure(s2.src, s2.tel, s2.wfs, r2)
            u2 = ctl2.step(s2.reconstructor @ sig)
            dm2 = s2.surf.surface(s2.m2c @ u2)
        if k % n_sub == n_sub - 1:
            sig = _measure(s1.src, s1.tel, s1.wfs, acc / n_sub)
            u1 = ctl1.step(s1.reconstructor @ sig)
            dm1 = s1.surf.surface(s1.m2c @ u1)
            acc[:] = 0.0
        if k >= burn and (k + 1) % cfg.science.psf_every_steps == 0:
            psf, coro = cam.images(final)
            psf_sum = psf.copy() if psf_sum is None else psf_sum + psf
            coro_sum = coro.copy() if coro_sum is None else coro_sum + coro
            n_psf += 1
        if progress and k % (100 * n_sub) == n_sub - 1:
            print(f"  peer step {k + 1}/{n_steps}: turbulence {w0[k] * 1e9:.0f} nm, "
                  f"stage 1 {w1[k] * 1e9:.0f} nm" +
                  (f", CAO {w2[k] * 1e9:.0f} nm" if two else ""), flush=True)
    loop_wall = time.perf_counter() - t0

    def rms_nm(w):
        return float(np.sqrt(np.mean(w[burn:] ** 2)) * 1e9)

    psf_long, coro_long = psf_sum / n_psf, coro_sum / n_psf
    sep, contrast, _ = contrast_curve(coro_long, psf_long.max(), cam.radius_lambda_d,
                                      width_lambda_d=cfg.science.annulus_width_lambda_d,
                                      r_max_lambda_d=cfg.science.field_lambda_d)
    return {"wfe_turbulence_nm": rms_nm(w0), "wfe_stage1_nm": rms_nm(w1),
            "wfe_stage2_nm": rms_nm(w2) if two else float("nan"),
            "separation_lambda_d": sep, "contrast": contrast,
            "strehl": float(psf_long.max()),
            "stage1_photons_per_subap_frame": s1.photons_per_subap_frame,
            "stage2_photons_per_subap_frame": s2.photons_per_subap_frame if two
            else float("nan"),
            "stage1_n_signal": int(s1.wfs.nSignal),
            "stage2_n_signal": int(s2.wfs.nSignal) if two else 0,
            "loop_wall_s": loop_wall, "build_wall_s": t_build,
            "wall_ms_per_simulated_ms": loop_wall * 1e3 / (n_steps * cfg.step_s * 1e3)}
