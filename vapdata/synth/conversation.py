"""A generative turn-taking process for two speakers, with the visual cues it implies.

The process alternates turns. A turn is a run of inter-pausal units (IPUs) of one
speaker separated by short pauses (holds); at its end the other speaker starts after a
gap or an overlap drawn around 200 ms (shifts); the listener produces short
backchannels now and then. Each IPU is a string of syllables (what the audio and the
mouth render). Visual cues are scheduled with the events they announce:

- ``precursor``: the next speaker opens the mouth and lifts the head a few hundred ms
  before every turn they take (shifts only; a speaker pausing to hold shows none);
- ``nod``: the listener nods just before every backchannel.

Audio is made identical for turn-final and turn-internal IPUs (same durations, same
pitch contour), so the precursor is information only the video carries.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

EXPERT, NOVICE = 0, 1
N_VOWELS = 6  # the vowel inventory of vapdata.synth.audio (a, e, i, o, u, schwa)
CONSONANTS = "bdgklmnprstvz"
VOWEL_LETTERS = "aeiouə"
BACKCHANNEL_WORDS = ("mhm", "yeah", "okay", "right", "uh-huh")
END_MARGIN_S = 0.5  # silence kept at the end of a session


@dataclass(frozen=True)
class TurnTakingStyle:
    """Parameters of the process, in seconds; defaults put event rates in NoXi's range."""

    ipu_median_s: float = 2.5
    ipu_sigma: float = 0.55  # log-normal spread of IPU durations
    ipu_range_s: tuple[float, float] = (0.6, 7.0)
    pause_median_s: float = 0.55  # pause between IPUs of one turn
    pause_sigma: float = 0.45
    pause_range_s: tuple[float, float] = (0.3, 2.0)
    ipus_per_turn: tuple[float, float] = (7.0, 3.5)  # mean per speaker (expert, novice)
    shift_offset_mean_s: float = 0.2  # floor-transfer offset: >0 gap, <0 overlap
    shift_offset_sd_s: float = 0.35
    shift_offset_range_s: tuple[float, float] = (-0.6, 1.2)
    backchannel_per_ipu: float = 0.5  # chance that the listener backchannels in an IPU
    backchannel_syllables: tuple[int, int] = (1, 3)
    syllable_range_s: tuple[float, float] = (0.13, 0.26)
    syllable_gap_s: float = 0.03  # largest gap between syllables of one IPU
    breath_chance: float = 0.35  # chance of an audible breath before an IPU after a pause
    # A precursor starts this long before the end of the turn it will take over, so it is
    # visible in the 0.5 s before the silence that shift prediction scores.
    precursor_lead_s: tuple[float, float] = (0.4, 0.8)
    nod_lead_s: tuple[float, float] = (0.3, 0.5)  # before a backchannel's onset
    nod_duration_s: float = 0.6
    lead_in_s: tuple[float, float] = (0.5, 1.5)  # silence at the session start


@dataclass(frozen=True)
class Syllable:
    """One syllable: time span, vowel index (into the audio vowel table), pitch factor."""

    start: float
    end: float
    vowel: int
    pitch: float
    consonant: bool


@dataclass(frozen=True)
class Utterance:
    """An IPU or a backchannel of one speaker: its syllables and a pseudo-transcript."""

    speaker: int
    kind: str  # "ipu" or "backchannel"
    syllables: tuple[Syllable, ...]
    text: str

    @property
    def start(self) -> float:
        return self.syllables[0].start

    @property
    def end(self) -> float:
        return self.syllables[-1].end


@dataclass(frozen=True)
class Cue:
    """A visual cue of one speaker: ``precursor`` (before a shift) or ``nod`` (before a BC)."""

    speaker: int
    kind: str
    start: float
    end: float


@dataclass(frozen=True)
class Breath:
    """An audible in-breath (annotated as BREATH, never as speech)."""

    speaker: int
    start: float
    end: float


@dataclass(frozen=True)
class Transition:
    """Ground truth of one turn boundary: ``shift`` or ``hold``, at the end of an IPU."""

    kind: str
    time: float  # end of the IPU before the pause / gap / overlap
    from_speaker: int
    to_speaker: int
    offset_s: float  # next onset minus this end (negative = overlap)


@dataclass
class Conversation:
    """Everything generated for one session, the single source for audio, video and labels."""

    duration: float
    utterances: list[Utterance] = field(default_factory=list)
    cues: list[Cue] = field(default_factory=list)
    breaths: list[Breath] = field(default_factory=list)
    transitions: list[Transition] = field(default_factory=list)

    def speech_of(self, speaker: int) -> list[Utterance]:
        """The speaker's utterances in time order."""
        return sorted((u for u in self.utterances if u.speaker == speaker), key=lambda u: u.start)

    def voice_segments(self, speaker: int) -> list[tuple[float, float]]:
        """Ground-truth speech segments (seconds) of one speaker, overlaps merged."""
        merged: list[list[float]] = []
        for u in self.speech_of(speaker):
            if merged and u.start <= merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], u.end)
            else:
                merged.append([u.start, u.end])
        return [(a, b) for a, b in merged]

    def va_frames(self, frame_hz: float) -> np.ndarray:
        """Ground-truth VA, ``(frames, 2)`` uint8, a frame active when its centre is speech."""
        n = int(self.duration * frame_hz)
        centres = (np.arange(n) + 0.5) / frame_hz
        va = np.zeros((n, 2), np.uint8)
        for speaker in (EXPERT, NOVICE):
            for start, end in self.voice_segments(speaker):
                va[(centres >= start) & (centres < end), speaker] = 1
        return va

    def summary(self) -> dict:
        """Counts and talk shares, for provenance and docs."""
        kinds = [t.kind for t in self.transitions]
        talk = [sum(b - a for a, b in self.voice_segments(s)) for s in (EXPERT, NOVICE)]
        return {
            "duration_s": round(self.duration, 3),
            "ipus": sum(u.kind == "ipu" for u in self.utterances),
            "backchannels": sum(u.kind == "backchannel" for u in self.utterances),
            "shifts": kinds.count("shift"),
            "holds": kinds.count("hold"),
            "talk_share": [round(t / self.duration, 3) for t in talk],
        }


def _lognormal(
    rng: np.random.Generator, median: float, sigma: float, lo: float, hi: float
) -> float:
    return float(np.clip(median * np.exp(sigma * rng.standard_normal()), lo, hi))


def _syllables(
    rng: np.random.Generator, start: float, duration: float, style: TurnTakingStyle
) -> tuple[Syllable, ...]:
    """Syllables filling about ``duration`` seconds from ``start`` (at least one)."""
    out: list[Syllable] = []
    t = start
    while not out or t < start + duration:
        length = rng.uniform(*style.syllable_range_s)
        out.append(
            Syllable(
                start=round(t, 4),
                end=round(t + length, 4),
                vowel=int(rng.integers(N_VOWELS)),
                pitch=float(np.exp(0.07 * rng.standard_normal())),
                consonant=bool(rng.random() < 0.7),
            )
        )
        t += length + rng.uniform(0.0, style.syllable_gap_s)
    return tuple(out)


def _pseudo_text(rng: np.random.Generator, syllables: tuple[Syllable, ...]) -> str:
    """Pseudo-words (one to three syllables each) spelling the syllables' vowels."""
    words, word = [], ""
    for syl in syllables:
        onset = CONSONANTS[int(rng.integers(len(CONSONANTS)))] if syl.consonant else ""
        word += onset + VOWEL_LETTERS[syl.vowel]
        if rng.random() < 0.45:
            words.append(word)
            word = ""
    if word:
        words.append(word)
    return " ".join(words)


class _Builder:
    """Accumulates one conversation; each method adds one kind of event."""

    def __init__(self, duration: float, rng: np.random.Generator, style: TurnTakingStyle):
        self.conv = Conversation(duration=duration)
        self.rng = rng
        self.style = style
        self.listener_busy_until = [0.0, 0.0]  # no backchannel/nod may start before this
        self.last_end = [0.0, 0.0]  # end of each speaker's latest utterance

    def ipu(self, speaker: int, start: float) -> Utterance:
        """An IPU from ``start``, cut short where the session ends."""
        s = self.style
        duration = _lognormal(self.rng, s.ipu_median_s, s.ipu_sigma, *s.ipu_range_s)
        duration = min(duration, self.conv.duration - END_MARGIN_S - s.syllable_range_s[1] - start)
        syllables = _syllables(self.rng, start, duration, s)
        utterance = Utterance(speaker, "ipu", syllables, _pseudo_text(self.rng, syllables))
        self.conv.utterances.append(utterance)
        self.listener_busy_until[speaker] = utterance.end + 1.0
        self.last_end[speaker] = utterance.end
        return utterance

    def breath_before(self, speaker: int, onset: float, silent_since: float) -> None:
        if onset - silent_since < 0.9 or self.rng.random() >= self.style.breath_chance:
            return
        end = onset - self.rng.uniform(0.08, 0.15)
        self.conv.breaths.append(Breath(speaker, end - self.rng.uniform(0.25, 0.4), end))

    def backchannel(self, listener: int, ipu: Utterance) -> None:
        """Maybe a backchannel by ``listener`` inside or just after ``ipu``, led by a nod."""
        s = self.style
        if self.rng.random() >= s.backchannel_per_ipu or ipu.end - ipu.start < 1.2:
            return
        onset = self.rng.uniform(ipu.start + 0.9, ipu.end + 0.15)
        nod_start = onset - self.rng.uniform(*s.nod_lead_s)
        if nod_start < self.listener_busy_until[listener]:
            return
        n_syllables = int(
            self.rng.integers(s.backchannel_syllables[0], s.backchannel_syllables[1] + 1)
        )
        syllables = _syllables(self.rng, onset, 0.0, s)
        while len(syllables) < n_syllables:
            t = syllables[-1].end + 0.01
            syllables += _syllables(self.rng, t, 0.0, s)
        word = BACKCHANNEL_WORDS[int(self.rng.integers(len(BACKCHANNEL_WORDS)))]
        bc = Utterance(listener, "backchannel", syllables, word)
        self.conv.utterances.append(bc)
        self.conv.cues.append(Cue(listener, "nod", nod_start, nod_start + s.nod_duration_s))
        self.listener_busy_until[listener] = bc.end + 1.5
        self.last_end[listener] = bc.end

    def precursor(self, speaker: int, turn_end: float, onset: float) -> None:
        """The incoming speaker's cue: from before the other's turn ends until just after onset."""
        lead = self.rng.uniform(*self.style.precursor_lead_s)
        start = min(turn_end - lead, onset - 0.2)  # overlapping starts still get a lead
        self.conv.cues.append(Cue(speaker, "precursor", start, onset + 0.15))


def generate_conversation(
    duration_s: float, rng: np.random.Generator, style: TurnTakingStyle | None = None
) -> Conversation:
    """Run the turn-taking process for ``duration_s`` seconds; everything ends before it."""
    s = style or TurnTakingStyle()
    b = _Builder(duration_s, rng, s)
    speaker = EXPERT if rng.random() < 0.7 else NOVICE
    t = rng.uniform(*s.lead_in_s)
    silent_since = [0.0, 0.0]
    latest_start = duration_s - END_MARGIN_S - s.ipu_range_s[0]  # room for one more IPU
    shift: Transition | None = None  # the turn change that starts the next turn
    while t < latest_start:
        listener = 1 - speaker
        if shift is not None:
            b.conv.transitions.append(shift)
            b.precursor(speaker, shift.time, t)
        n_ipus = int(rng.geometric(1.0 / s.ipus_per_turn[speaker]))
        for j in range(n_ipus):
            b.breath_before(speaker, t, silent_since[speaker])
            ipu = b.ipu(speaker, t)
            pause = _lognormal(rng, s.pause_median_s, s.pause_sigma, *s.pause_range_s)
            last = j == n_ipus - 1 or ipu.end + pause >= latest_start
            if not last:  # a listener about to take the turn does not backchannel
                b.backchannel(listener, ipu)
            silent_since[speaker] = ipu.end
            if last:
                break
            b.conv.transitions.append(Transition("hold", ipu.end, speaker, speaker, pause))
            t = ipu.end + pause
        offset = float(
            np.clip(rng.normal(s.shift_offset_mean_s, s.shift_offset_sd_s), *s.shift_offset_range_s)
        )
        t = max(ipu.end + offset, b.last_end[listener] + 0.3)
        shift = Transition("shift", ipu.end, speaker, listener, t - ipu.end)
        speaker = listener
    b.conv.utterances.sort(key=lambda u: u.start)
    b.conv.cues.sort(key=lambda c: c.start)
    return b.conv
