"""Synthetic EMG-FK-like recordings: a forearm model that a decoder can learn.

The model, per subject (all parameters drawn from the seed and the subject
number, so the same pair always gives the same recording):

Kinematics
    Ten latent flexion levels in [0, 1] (thumb CMC and MCP/IP; MCP and PIP/DIP
    of each finger) move from posture to posture along minimum-jerk
    transitions (0.4–1.5 s) separated by holds (0.2–1.5 s).  A posture is a
    grasp prototype (open, fist, pinch, point, tripod, ...) plus noise, or a
    free posture drawn with neighbouring-finger couplings (middle–ring and
    ring–pinky move together).  The 15 interior joint angles (straight ≈ 180°)
    follow from the latents with anatomical couplings (DIP ≈ ⅔ PIP) and
    per-subject ranges.

Muscles
    Twelve virtual muscles, a flexor and an extensor per finger and two for the
    thumb, plus two co-contracting forearm muscles.  A muscle's activation is
    a *hold* term (flexors hold flexion, extensors hold extension) plus a
    *move* term (the positive part of the velocity it drives), smoothed with a
    30 ms low-pass.  Each muscle's source is white noise through its own
    band-pass, centred between 30 and 130 Hz (flexors lower, extensors higher),
    scaled by its activation.

Electrodes
    Eight electrodes evenly around the forearm, rotated per subject; each
    muscle lies at an angle and depth and projects with a Gaussian spatial
    profile; every channel is referenced to a common electrode that picks up a
    little of every muscle; per-channel contact gains.  On top: 50 Hz
    powerline with 100 and 150 Hz harmonics (slowly varying amplitude),
    white electrode noise, and a slow baseline drift.  Values are µV.

Offset
    Optionally the stored angles lag the EMG by a constant offset (as in a
    recording whose kinematics were not synchronised).

Re-donned session (``donned=True``)
    The same subject putting the armband on again another day: the same anatomy
    (muscles, spectra, joint ranges, the electrode-independent parameters), but the
    electrode ring rotated by 0.8–1.2 electrode spacings (either way; a fractional
    rotation), new contact gains per electrode (×0.7–1.4 on the first session's) and new
    motion and noise (other posture sequence).  Its extra parameters come from their own
    random stream, so the first session is bit for bit what it was without the option.

Population (``population=True``)
    People of one population, as a cross-person evaluation needs: by default every subject
    number draws an anatomy of its own (other muscle roles' gains, positions, spectra), so two
    subjects share little but the plan of the forearm. In population mode the muscles' layout
    and roles (the drive matrix, the muscles' angles, spreads and depths, the spectra, the
    reference pickup) are drawn once from the seed's population stream, and each person
    perturbs them from a stream of their own: muscle gains ×0.85–1.15 per drive entry, muscle
    positions ±0.12 rad, spectra ×0.9–1.1 overall and ×0.95–1.05 per muscle, forearm size
    ×0.85–1.15 (spreads narrower and depth gains smaller on a thicker forearm, plus ×0.8–1.2 per
    muscle), the ring's placement (its rotation, ±π/8), contact gains, joint ranges, amplitude,
    noise, powerline and drift. Motion is each person's own. A re-donned session of a person
    works as for any subject.

IMU
    Three gyroscope (deg/s) and three accelerometer (g) channels from a slowly
    wandering forearm orientation.

Generation is stateful and chunk-invariant: :meth:`SyntheticSubject.generate`
called with any chunk sizes yields the same samples as one call, so the live
source streams exactly the recording the offline writer would write.
"""

import numpy as np

from edge.core.filters import SosFilter, butter_sos
from edge.joints import JOINT_NAMES  # noqa: F401 - the recordings name their angles by it

EMG_NAMES = tuple(f"EMG {i}" for i in range(1, 9))
ANGLE_NAMES = tuple(f"Angle {i}" for i in range(1, 16))
IMU_NAMES = ("Gyro X", "Gyro Y", "Gyro Z", "Accel X", "Accel Y", "Accel Z")

N_LATENT = 10  # thumb CMC, thumb MCP/IP, then (MCP, PIP) for index, middle, ring, pinky
_PROTOTYPES = np.array([
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # open hand
    [0.8, 0.9, 0.9, 1.0, 0.9, 1.0, 0.9, 1.0, 0.9, 1.0],  # fist
    [0.7, 0.6, 0.5, 0.6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # pinch
    [0.6, 0.7, 0.0, 0.0, 0.9, 1.0, 0.9, 1.0, 0.9, 1.0],  # point
    [0.7, 0.5, 0.5, 0.5, 0.5, 0.5, 0.0, 0.1, 0.0, 0.1],  # tripod
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.9, 1.0, 0.9, 1.0],  # peace-like
    [0.3, 0.2, 0.4, 0.3, 0.5, 0.4, 0.6, 0.5, 0.7, 0.6],  # cylinder grasp
])
# Latent couplings for free postures (index, middle, ring, pinky neighbours).
# A mixing factor (identity plus neighbour links) keeps the correlation matrix SPD.
_LINKS = np.eye(N_LATENT)
for a, b, r in ((0, 1, 0.5), (2, 3, 0.6), (4, 5, 0.6), (6, 7, 0.6), (8, 9, 0.6),
                (4, 6, 0.5), (5, 7, 0.5), (6, 8, 0.7), (7, 9, 0.7), (2, 4, 0.3)):
    _LINKS[a, b] = _LINKS[b, a] = r
_COUPLING_FACTOR = _LINKS / np.linalg.norm(_LINKS, axis=1, keepdims=True)


class SyntheticSubject:
    """A stateful generator of one subject's EMG, IMU and joint angles.

    Parameters
    ----------
    seed : int
    subject : int
        Subject number; changes the anatomy, electrode placement and spectra.
    fs : float
        Sampling rate in Hz.
    offset_ms : float
        Constant lag of the stored angles behind the EMG (>= 0).
    donned : bool
        The re-donned session of this subject (module docstring).
    population : bool
        A person of the seed's population (module docstring): the shared anatomy with
        personal perturbations, instead of an anatomy of their own.
    contact_drift : array_like, shape (8,), optional
        A slow drift of the contact gains over the session (skin impedance, a sliding band):
        electrode k's muscle signal is scaled by ``exp(contact_drift[k] · minutes)`` since
        the first sample. None: constant contacts (bit for bit as without it).

    Attributes
    ----------
    ring_shift : float
        Rotation of the electrode ring against the first session, in electrode spacings
        (0.0 for the first session).
    contact_change : ndarray, shape (8,)
        Contact gains relative to the first session's (ones for the first session).
    """

    n_emg = 8
    n_muscles = 14

    def __init__(self, seed=0, subject=1, fs=500.0, offset_ms=0.0, donned=False,
                 population=False, contact_drift=None):
        if offset_ms < 0:
            raise ValueError(f"offset_ms must be >= 0, got {offset_ms}")
        self.seed, self.subject, self.fs = int(seed), int(subject), float(fs)
        self.donned, self.population = bool(donned), bool(population)
        self.offset_samples = int(round(offset_ms * self.fs / 1000.0))
        anat = np.random.default_rng([self.seed, self.subject, 1])
        # the first session's streams keep their seeds; a donned session's motion, noise
        # and re-placement draw from streams of their own
        extra = [4] if self.donned else []
        self._motion_rng = np.random.default_rng([self.seed, self.subject, 2, *extra])
        self._noise_rng = np.random.default_rng([self.seed, self.subject, 3, *extra])
        self.ring_shift, self.contact_change = 0.0, np.ones(self.n_emg)
        if self.donned:
            don = np.random.default_rng([self.seed, self.subject, 5])
            self.ring_shift = float(don.choice([-1.0, 1.0]) * don.uniform(0.8, 1.2))
            self.contact_change = don.uniform(0.7, 1.4, self.n_emg)
        if self.population:
            # the layout and roles every person shares, then this person's own variation
            self._draw_anatomy(np.random.default_rng([self.seed, 0, 7]))
            self._personalise(np.random.default_rng([self.seed, self.subject, 6]))
        else:
            self._draw_anatomy(anat)
        self._mix()
        self.contact_drift = None if contact_drift is None else \
            np.asarray(contact_drift, dtype=float).reshape(self.n_emg)
        self._init_state()

    # ------------------------------------------------------------------ parameters
    def _draw_anatomy(self, rng):
        m, k = self.n_muscles, self.n_emg
        self._draw_ranges(rng)
        # drive matrix: muscles (rows) by latents (cols)
        drive = np.zeros((m, N_LATENT))
        for f in range(4):  # finger flexor (PIP-heavy) and extensor
            mcp, pip = 2 + 2 * f, 3 + 2 * f
            drive[2 * f, [mcp, pip]] = [0.6, 1.0]
            drive[2 * f + 1, [mcp, pip]] = [1.0, 0.5]
        drive[8, [0, 1]] = [1.0, 0.6]  # thumb flexor / opposition
        drive[9, [0, 1]] = [0.4, 1.0]  # thumb extensor
        drive[10, 2:10] = 0.25  # intrinsic co-flexor
        drive[11, 2:10:2] = 0.3  # wrist stabiliser
        drive[12, [3, 5]] = [0.5, 0.5]  # index/middle deep flexor
        drive[13, [7, 9]] = [0.5, 0.5]  # ring/pinky deep flexor
        drive *= rng.uniform(0.8, 1.2, drive.shape)
        self.drive = drive
        # which muscles are extensors (hold extension, fire on opening)
        self.extensor = np.zeros(m, dtype=bool)
        self.extensor[[1, 3, 5, 7, 9]] = True
        # spectra: flexors lower, extensors higher, per-subject shift
        centre = np.where(self.extensor, rng.uniform(75, 120, m), rng.uniform(35, 75, m))
        centre *= rng.uniform(0.9, 1.1)
        self.centre_hz = centre
        self._source_filters()
        # geometry: muscle angle around the forearm (rad), spread, depth gain
        phi = np.linspace(0, 2 * np.pi, m, endpoint=False) + rng.normal(0, 0.15, m)
        phi[self.extensor] += np.pi  # extensors on the dorsal side
        self.phi = phi
        self.spread = rng.uniform(0.45, 0.9, m)
        self.depth_gain = rng.uniform(0.4, 1.0, m)
        self.ring_rotation = rng.uniform(-np.pi / 8, np.pi / 8)
        self.ref_pickup = rng.uniform(0.05, 0.15, m)  # common reference, times the depth gain
        self._draw_contacts_and_noise(rng)
        self._act = SosFilter(butter_sos(1, 1.0 / (2 * np.pi * 0.030), self.fs), m)
        self._drift = SosFilter(butter_sos(1, 0.3, self.fs), k)
        self._orient = SosFilter(butter_sos(2, 0.5, self.fs), 3)

    def _personalise(self, rng):
        """Population mode: this person's perturbations of the shared anatomy (drawn into it
        by :meth:`_draw_anatomy` from the population's stream), from their own stream."""
        m = self.n_muscles
        self._draw_ranges(rng)
        self.drive = self.drive * rng.uniform(0.85, 1.15, self.drive.shape)  # muscle gains
        self.phi = self.phi + rng.normal(0, 0.12, m)  # muscle positions
        self.centre_hz = (self.centre_hz * rng.uniform(0.9, 1.1)  # spectra
                          * rng.uniform(0.95, 1.05, m))
        self._source_filters()
        size = rng.uniform(0.85, 1.15)  # forearm size: a thicker one spreads a muscle less
        self.spread = self.spread / size
        self.depth_gain = self.depth_gain * rng.uniform(0.8, 1.2, m) / size
        self.ring_rotation = rng.uniform(-np.pi / 8, np.pi / 8)  # where the ring sits
        self._draw_contacts_and_noise(rng)

    def _draw_ranges(self, rng):
        """Joint ranges (degrees of flexion from straight), the person's own."""
        self.range_mcp = 85.0 * rng.uniform(0.85, 1.1)
        self.range_pip = 100.0 * rng.uniform(0.85, 1.1)
        self.range_thumb = np.array([40.0, 55.0, 70.0]) * rng.uniform(0.85, 1.15, 3)

    def _draw_contacts_and_noise(self, rng):
        """Contact gains, amplitude, electrode noise, powerline and drift: the person's and
        the electrodes' own."""
        k = self.n_emg
        self.contact = rng.uniform(0.7, 1.3, k)
        self.amplitude_uv = 60.0 * rng.uniform(0.7, 1.3)
        self.noise_uv = rng.uniform(2.0, 4.0)
        self.line_uv = rng.uniform(5.0, 30.0, k)
        self.line_phase = rng.uniform(0, 2 * np.pi, (3, k))
        self.drift_uv = rng.uniform(50.0, 200.0, k)

    def _source_filters(self):
        self._src = [
            SosFilter(butter_sos(2, [c * 0.6, min(c * 1.5, 0.45 * self.fs)], self.fs,
                                 "bandpass"), 1)
            for c in self.centre_hz
        ]

    def _mix(self):
        """The electrodes' mixing matrix from the geometry, the reference and the contacts
        (the ring shifted by :attr:`ring_shift` and the contacts changed for a donned
        session)."""
        k = self.n_emg
        theta = 2 * np.pi * (np.arange(k) + self.ring_shift) / k + self.ring_rotation
        d = np.angle(np.exp(1j * (theta[:, None] - self.phi[None, :])))
        mix = self.depth_gain * np.exp(-(d**2) / (2 * self.spread**2))
        ref = self.ref_pickup * self.depth_gain
        contact = self.contact * self.contact_change
        self.mixing = contact[:, None] * (mix - ref[None, :])

    def _init_state(self):
        self.n_generated = 0
        for f in (*self._src, self._act, self._drift, self._orient):
            f.reset()
        self._orient_prev = np.zeros((3, 1))
        self._q_from = np.zeros(N_LATENT)
        self._q_to = self._draw_posture()
        self._seg_start = 0
        self._seg_move, self._seg_hold = self._draw_durations()
        self._delay = None  # filled on first chunk with the first angles

    def _draw_posture(self):
        rng = self._motion_rng
        if rng.random() < 0.4:
            q = _PROTOTYPES[rng.integers(len(_PROTOTYPES))] + rng.normal(0, 0.08, N_LATENT)
        else:
            z = _COUPLING_FACTOR @ rng.normal(0, 1.3, N_LATENT)
            q = 1 / (1 + np.exp(-z))
        return np.clip(q, 0, 1)

    def _draw_durations(self):
        rng = self._motion_rng
        return int(rng.uniform(0.4, 1.5) * self.fs), int(rng.uniform(0.2, 1.5) * self.fs)

    # ------------------------------------------------------------------ generation
    def _latents(self, n):
        """Latent flexion q and its velocity dq (per second), shape (N_LATENT, n)."""
        q = np.empty((N_LATENT, n))
        dq = np.empty((N_LATENT, n))
        t = self.n_generated
        pos = 0
        while pos < n:
            local = t + pos - self._seg_start
            seg_len = self._seg_move + self._seg_hold
            take = min(seg_len - local, n - pos)
            u = (local + np.arange(take)) / self._seg_move
            moving = u < 1
            uc = np.minimum(u, 1.0)
            s = 10 * uc**3 - 15 * uc**4 + 6 * uc**5
            ds = np.where(moving, (30 * uc**2 - 60 * uc**3 + 30 * uc**4), 0.0)
            ds *= self.fs / self._seg_move
            delta = (self._q_to - self._q_from)[:, None]
            q[:, pos : pos + take] = self._q_from[:, None] + delta * s
            dq[:, pos : pos + take] = delta * ds
            pos += take
            if local + take == seg_len:
                self._q_from = self._q_to
                self._q_to = self._draw_posture()
                self._seg_start = t + pos
                self._seg_move, self._seg_hold = self._draw_durations()
        return q, dq

    def _angles(self, q):
        a = np.empty((15, q.shape[1]))
        th = self.range_thumb
        a[0] = 180 - th[0] * q[0]
        a[1] = 180 - th[1] * q[1]
        a[2] = 180 - th[2] * (0.8 * q[1] + 0.2 * q[0])
        for f in range(4):
            mcp, pip = q[2 + 2 * f], q[3 + 2 * f]
            a[3 + 3 * f] = 180 - self.range_mcp * mcp
            a[4 + 3 * f] = 180 - self.range_pip * pip
            a[5 + 3 * f] = 180 - 0.65 * self.range_pip * pip - 5 * mcp
        return a

    def generate(self, n):
        """Generate the next ``n`` samples.

        Returns
        -------
        emg : ndarray, shape (8, n)
            µV.
        imu : ndarray, shape (6, n)
            Gyroscope (deg/s) then accelerometer (g).
        angles : ndarray, shape (15, n)
            Interior joint angles in degrees, in :data:`JOINT_NAMES` order.
        """
        n = int(n)
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        q, dq = self._latents(n)
        angles = self._angles(q)
        # draws are sample-major so that any chunking gives the same numbers
        noise = self._noise_rng.standard_normal((n, self.n_muscles + self.n_emg * 2 + 3)).T
        m = self.n_muscles
        flex = self.drive @ q
        ext_hold = self.drive @ (1 - q)
        vel = self.drive @ dq
        hold = np.where(self.extensor[:, None], 0.5 * ext_hold, flex)
        move = np.where(self.extensor[:, None], np.maximum(-vel, 0), np.maximum(vel, 0))
        act = 0.05 + 0.5 * hold + 0.3 * move
        act = np.maximum(self._act.process(act), 0.0)
        src = np.empty((m, n))
        for i, f in enumerate(self._src):
            src[i] = f.process(noise[i : i + 1])[0]
        emg = self.amplitude_uv * (self.mixing @ (act * src * 3.0))
        t = (self.n_generated + np.arange(n)) / self.fs
        if self.contact_drift is not None:
            emg *= np.exp(self.contact_drift[:, None] * (t / 60.0))
        line_mod = 1 + 0.3 * np.sin(2 * np.pi * 0.05 * t)
        for h, rel in enumerate((1.0, 0.3, 0.15)):
            emg += (rel * self.line_uv[:, None] * line_mod
                    * np.sin(2 * np.pi * 50 * (h + 1) * t + self.line_phase[h][:, None]))
        emg += self.noise_uv * noise[m : m + self.n_emg]
        emg += self.drift_uv[:, None] * self._drift.process(
            noise[m + self.n_emg : m + 2 * self.n_emg] * 30.0)
        orient = self._orient.process(noise[m + 2 * self.n_emg :] * 2.0)
        # backward difference against the previous chunk's last sample keeps it chunk-invariant
        prev = np.concatenate([self._orient_prev, orient], axis=1)
        gyro = np.diff(prev, axis=1) * self.fs * np.degrees(1.0)
        if n:
            self._orient_prev = orient[:, -1:].copy()
        accel = np.stack([np.sin(orient[0]), np.sin(orient[1]), np.cos(orient[0])])
        imu = np.vstack([gyro, accel])
        angles = self._lag(angles)
        self.n_generated += n
        return emg, imu, angles

    def _lag(self, angles):
        d = self.offset_samples
        if d == 0:
            return angles
        if self._delay is None:
            first = angles[:, :1] if angles.shape[1] else np.full((15, 1), 180.0)
            self._delay = np.repeat(first, d, axis=1)
        both = np.concatenate([self._delay, angles], axis=1)
        self._delay = both[:, -d:]
        return both[:, : angles.shape[1]]


def synthetic_recording(seed=0, subject=1, minutes=1.0, fs=500.0, offset_ms=0.0,
                        chunk=5000, donned=False, population=False):
    """Generate a whole recording (``donned``: the subject's re-donned session;
    ``population``: a person of the seed's population).

    Returns
    -------
    emg : ndarray, shape (8, n_times)
    imu : ndarray, shape (6, n_times)
    angles : ndarray, shape (15, n_times)
    """
    gen = SyntheticSubject(seed, subject, fs, offset_ms, donned, population)
    total = int(round(minutes * 60 * fs))
    parts = [gen.generate(min(chunk, total - i)) for i in range(0, total, chunk)]
    if not parts:
        return np.zeros((8, 0)), np.zeros((6, 0)), np.zeros((15, 0))
    return tuple(np.concatenate(p, axis=1) for p in zip(*parts, strict=True))
