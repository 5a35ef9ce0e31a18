"""The phoneme inventory and the mappings into it.

The canonical set is the 39 ARPAbet phonemes of the CMU dictionary, stress
digits stripped, plus ``sil`` for silence. Everything that enters dam_live
(aligner output, TTS events, viseme streams) is converted to it here:

- ARPAbet in any case, with or without stress digits (``"ah0"`` -> ``"AH"``);
  ``sp``, ``SIL``, ``<sil>``, ``pau`` and the empty string are silence.
- IPA as espeak-ng and Cartesia write it, including diphthongs, affricates
  with or without a tie bar, length marks and stress marks
  (:func:`ipa_to_phonemes`).
- Viseme labels, when a source sends visemes instead of phonemes
  (:func:`viseme_to_phoneme`): the 15 Oculus visemes, the 22 Azure/SAPI ids
  and the Amazon Polly viseme letters. A viseme becomes one representative
  phoneme of its group.

An unknown symbol raises :class:`~dam_live.errors.PhonemeError` by default.
A :class:`PhonemeMapper` built with ``on_unknown="fallback"`` instead maps it
to a fallback phoneme, logs it once per symbol and counts it.
"""

from __future__ import annotations

import logging
import unicodedata
from collections import Counter
from typing import Literal

from .errors import PhonemeError

__all__ = [
    "SILENCE",
    "ARPABET",
    "PHONEMES",
    "VOWELS",
    "OCULUS_VISEMES",
    "canonical",
    "is_canonical",
    "ipa_to_phonemes",
    "viseme_to_phoneme",
    "phoneme_to_oculus",
    "PhonemeMapper",
]

logger = logging.getLogger(__name__)

SILENCE = "sil"

#: The 39 ARPAbet phonemes of the CMU dictionary, in its order.
ARPABET: tuple[str, ...] = (
    "AA", "AE", "AH", "AO", "AW", "AY", "B", "CH", "D", "DH", "EH", "ER",
    "EY", "F", "G", "HH", "IH", "IY", "JH", "K", "L", "M", "N", "NG", "OW",
    "OY", "P", "R", "S", "SH", "T", "TH", "UH", "UW", "V", "W", "Y", "Z", "ZH",
)  # fmt: skip

#: The canonical inventory: silence first, then ARPAbet.
PHONEMES: tuple[str, ...] = (SILENCE, *ARPABET)

VOWELS: frozenset[str] = frozenset(
    {"AA", "AE", "AH", "AO", "AW", "AY", "EH", "ER", "EY", "IH", "IY", "OW", "OY", "UH", "UW"}
)

_SILENCE_ALIASES = {"", "sil", "sp", "spn", "<sil>", "sil0", "pau", "silence", "_", "#", "h#"}
_CANONICAL_SET = frozenset(PHONEMES)

# --- IPA -------------------------------------------------------------------
# Longest match first. Values are one or more ARPAbet phonemes; a token that
# maps to two (a rhotic vowel written as one symbol) splits its time.
_IPA: dict[str, tuple[str, ...]] = {
    # diphthongs and affricates (checked before their parts)
    "aɪ": ("AY",), "ɑɪ": ("AY",), "ʌɪ": ("AY",),
    "aʊ": ("AW",), "ɑʊ": ("AW",), "æʊ": ("AW",),
    "eɪ": ("EY",), "ɛɪ": ("EY",), "ej": ("EY",),
    "oʊ": ("OW",), "əʊ": ("OW",), "ɔʊ": ("OW",), "ow": ("OW",),
    "ɔɪ": ("OY",), "oɪ": ("OY",),
    "ɪə": ("IH", "AH"), "iə": ("IY", "AH"), "eə": ("EH", "AH"), "ɛə": ("EH", "AH"),
    "ʊə": ("UH", "AH"),
    "ɑɹ": ("AA", "R"), "ɔɹ": ("AO", "R"), "ɛɹ": ("EH", "R"), "ɪɹ": ("IH", "R"),
    "ʊɹ": ("UH", "R"), "əɹ": ("ER",), "ɜɹ": ("ER",),
    "tʃ": ("CH",), "dʒ": ("JH",), "ts": ("T", "S"), "dz": ("D", "Z"),
    "əl": ("AH", "L"), "ən": ("AH", "N"),
    # vowels
    "ɑ": ("AA",), "ɒ": ("AA",), "a": ("AA",), "æ": ("AE",), "ʌ": ("AH",),
    "ə": ("AH",), "ɐ": ("AH",), "ɔ": ("AO",), "ɛ": ("EH",), "e": ("EH",),
    "ɜ": ("ER",), "ɝ": ("ER",), "ɚ": ("ER",), "ɪ": ("IH",), "ᵻ": ("IH",),
    "ɨ": ("IH",), "i": ("IY",), "o": ("OW",), "ʊ": ("UH",), "u": ("UW",),
    "ʉ": ("UW",), "ɯ": ("UW",), "y": ("UW",),
    # consonants
    "b": ("B",), "d": ("D",), "ð": ("DH",), "f": ("F",), "ɡ": ("G",), "g": ("G",),
    "h": ("HH",), "x": ("HH",), "ç": ("HH",), "χ": ("HH",), "k": ("K",), "l": ("L",),
    "ɫ": ("L",), "ɬ": ("L",), "m": ("M",), "ɱ": ("M",), "n": ("N",), "ɲ": ("N",),
    "ŋ": ("NG",), "p": ("P",), "ɹ": ("R",), "r": ("R",), "ɾ": ("D",), "ɻ": ("R",),
    "ʁ": ("R",), "s": ("S",), "ʃ": ("SH",), "t": ("T",), "θ": ("TH",), "v": ("V",),
    "w": ("W",), "ʍ": ("W",), "j": ("Y",), "z": ("Z",), "ʒ": ("ZH",),
    "ʔ": ("T",), "β": ("B",), "ɣ": ("G",), "ʎ": ("L",),
}  # fmt: skip
_IPA_MAX = max(len(k) for k in _IPA)
# Marks that change length, stress, syllabicity or voice quality but not the
# mouth shape's class: stripped before matching.
_IPA_IGNORED = set("ːˑˈˌ.|‖͡‿̩̯̃ʰʲʷ̥̬̪˞ˤ-'’,;:!?\u200d")

# --- visemes -----------------------------------------------------------------
#: The 15 Oculus / Meta visemes in their index order (VRChat's Viseme 0-14).
OCULUS_VISEMES: tuple[str, ...] = (
    "sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR", "aa", "E", "ih", "oh", "ou",
)  # fmt: skip

_OCULUS_TO_PHONEME = {
    "sil": SILENCE, "PP": "P", "FF": "F", "TH": "TH", "DD": "D", "kk": "K",
    "CH": "CH", "SS": "S", "nn": "N", "RR": "R", "aa": "AA", "E": "EH",
    "ih": "IH", "oh": "OW", "ou": "UW",
}  # fmt: skip

# SAPI / Azure viseme ids 0-21 (protocols.md): one representative each.
_AZURE_TO_PHONEME = (
    SILENCE, "AH", "AA", "AO", "EH", "ER", "IY", "UW", "OW", "AW", "OY",
    "AY", "HH", "R", "L", "S", "SH", "TH", "F", "D", "K", "P",
)  # fmt: skip

# Amazon Polly viseme letters (case-sensitive).
_POLLY_TO_PHONEME = {
    "sil": SILENCE, "p": "P", "t": "T", "S": "SH", "T": "TH", "f": "F", "k": "K",
    "i": "IY", "r": "R", "s": "S", "u": "UW", "@": "AH", "a": "AA", "e": "EH",
    "E": "ER", "o": "OW", "O": "AO", "l": "L", "J": "SH", "B": "B",
}  # fmt: skip

# ARPAbet -> Oculus viseme (protocols.md's common mapping; SH/ZH -> CH,
# L -> nn, HH -> kk).
_PHONEME_TO_OCULUS = {
    SILENCE: "sil",
    **dict.fromkeys(("AA", "AE", "AH", "AY"), "aa"),
    **dict.fromkeys(("EH", "EY"), "E"),
    **dict.fromkeys(("IH", "IY", "Y"), "ih"),
    **dict.fromkeys(("AO", "OW", "OY", "AW"), "oh"),
    **dict.fromkeys(("UH", "UW", "W"), "ou"),
    **dict.fromkeys(("P", "B", "M"), "PP"),
    **dict.fromkeys(("F", "V"), "FF"),
    **dict.fromkeys(("TH", "DH"), "TH"),
    **dict.fromkeys(("T", "D"), "DD"),
    **dict.fromkeys(("K", "G", "HH"), "kk"),
    **dict.fromkeys(("CH", "JH", "SH", "ZH"), "CH"),
    **dict.fromkeys(("S", "Z"), "SS"),
    **dict.fromkeys(("N", "NG", "L"), "nn"),
    **dict.fromkeys(("R", "ER"), "RR"),
}

VisemeScheme = Literal["oculus", "azure", "polly"]


def is_canonical(symbol: str) -> bool:
    """True if *symbol* is already one of :data:`PHONEMES`."""
    return symbol in _CANONICAL_SET


def canonical(symbol: str) -> str:
    """Return the canonical phoneme for an ARPAbet-style *symbol*.

    Case and stress digits are ignored (``"ah0"`` -> ``"AH"``); silence
    aliases (``sp``, ``SIL``, ``<sil>``, ``pau``, ``""``) give ``"sil"``.

    Raises
    ------
    PhonemeError
        If the symbol is not ARPAbet or a silence alias.
    """
    if symbol in _CANONICAL_SET:
        return symbol
    if not isinstance(symbol, str):
        raise PhonemeError(f"phoneme must be a string, got {type(symbol).__name__}")
    cleaned = symbol.strip()
    if cleaned.lower() in _SILENCE_ALIASES:
        return SILENCE
    stripped = cleaned.rstrip("012").upper()
    if stripped in _CANONICAL_SET and stripped != SILENCE.upper():
        return stripped
    raise PhonemeError(
        f"unknown phoneme {symbol!r}: expected one of the 39 ARPAbet phonemes "
        f"(stress digits allowed) or a silence alias (sil, sp, <sil>); for IPA use "
        f"ipa_to_phonemes(), for visemes viseme_to_phoneme()"
    )


def ipa_to_phonemes(text: str) -> list[str]:
    """Convert an IPA string (one phoneme or a whole word) to canonical phonemes.

    Stress, length and syllabicity marks and tie bars are ignored; diphthongs
    and affricates are matched before their parts (``"aɪ"`` -> ``["AY"]``,
    ``"t͡ʃ"`` -> ``["CH"]``). Whitespace and an empty string give ``[]``.

    Raises
    ------
    PhonemeError
        If a character cannot be matched.
    """
    if not isinstance(text, str):
        raise PhonemeError(f"IPA must be a string, got {type(text).__name__}")
    normalised = unicodedata.normalize("NFD", text)
    chars = "".join(ch for ch in normalised if ch not in _IPA_IGNORED and not ch.isspace())
    chars = unicodedata.normalize("NFC", chars)
    out: list[str] = []
    i = 0
    while i < len(chars):
        for width in range(min(_IPA_MAX, len(chars) - i), 0, -1):
            phones = _IPA.get(chars[i : i + width])
            if phones is not None:
                out.extend(phones)
                i += width
                break
        else:
            # A combining mark we do not list: ignore rather than fail.
            if unicodedata.combining(chars[i]):
                i += 1
                continue
            raise PhonemeError(
                f"unknown IPA symbol {chars[i]!r} (U+{ord(chars[i]):04X}) in {text!r}"
            )
    return out


def viseme_to_phoneme(label: str | int, scheme: VisemeScheme) -> str:
    """Map a viseme label to one representative canonical phoneme.

    Parameters
    ----------
    label : str or int
        ``"PP"`` or index 0-14 for ``scheme="oculus"``; id 0-21 for
        ``"azure"``; a Polly letter such as ``"p"`` or ``"@"`` for ``"polly"``.
    scheme : {"oculus", "azure", "polly"}
    """
    if scheme == "oculus":
        if isinstance(label, int) and not isinstance(label, bool):
            if 0 <= label < len(OCULUS_VISEMES):
                return _OCULUS_TO_PHONEME[OCULUS_VISEMES[label]]
        elif isinstance(label, str):
            for name, phoneme in _OCULUS_TO_PHONEME.items():
                if label == name or label.lower() in (name.lower(), "viseme_" + name.lower()):
                    return phoneme
    elif scheme == "azure":
        try:
            index = int(label)
        except (TypeError, ValueError):
            index = -1
        if 0 <= index < len(_AZURE_TO_PHONEME) and not isinstance(label, bool):
            return _AZURE_TO_PHONEME[index]
    elif scheme == "polly":
        if isinstance(label, str) and label in _POLLY_TO_PHONEME:
            return _POLLY_TO_PHONEME[label]
    else:
        raise PhonemeError(f"unknown viseme scheme {scheme!r}: use 'oculus', 'azure' or 'polly'")
    raise PhonemeError(f"unknown {scheme} viseme {label!r}")


def phoneme_to_oculus(phoneme: str) -> str:
    """The Oculus viseme name of a canonical phoneme (``"P"`` -> ``"PP"``)."""
    return _PHONEME_TO_OCULUS[canonical(phoneme)]


class PhonemeMapper:
    """Converts symbols to canonical phonemes with a policy for unknown ones.

    Parameters
    ----------
    on_unknown : {"raise", "fallback"}, default "raise"
        ``"raise"``: an unknown symbol raises PhonemeError. ``"fallback"``:
        it maps to *fallback*, is logged once per distinct symbol and
        counted in :attr:`unknown`.
    fallback : str, default "sil"
        The canonical phoneme used for unknown symbols.
    """

    def __init__(
        self,
        *,
        on_unknown: Literal["raise", "fallback"] = "raise",
        fallback: str = SILENCE,
    ) -> None:
        if on_unknown not in ("raise", "fallback"):
            raise PhonemeError(f"on_unknown must be 'raise' or 'fallback', got {on_unknown!r}")
        self.on_unknown = on_unknown
        self.fallback = canonical(fallback)
        #: Count of unknown symbols seen, by symbol.
        self.unknown: Counter[str] = Counter()

    @property
    def unknown_total(self) -> int:
        return sum(self.unknown.values())

    def _miss(self, symbol: str, error: PhonemeError) -> str:
        if self.on_unknown == "raise":
            raise error
        if symbol not in self.unknown:
            logger.warning("%s; using %r instead", error, self.fallback)
        self.unknown[symbol] += 1
        return self.fallback

    def canonical(self, symbol: str) -> str:
        try:
            return canonical(symbol)
        except PhonemeError as error:
            return self._miss(str(symbol), error)

    def ipa(self, text: str) -> list[str]:
        try:
            return ipa_to_phonemes(text)
        except PhonemeError as error:
            return [self._miss(str(text), error)]

    def viseme(self, label: str | int, scheme: VisemeScheme) -> str:
        try:
            return viseme_to_phoneme(label, scheme)
        except PhonemeError as error:
            return self._miss(f"{scheme}:{label}", error)
