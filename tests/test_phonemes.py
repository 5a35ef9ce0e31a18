import pytest

from dam_live.errors import PhonemeError
from dam_live.phonemes import (
    ARPABET,
    OCULUS_VISEMES,
    PHONEMES,
    SILENCE,
    PhonemeMapper,
    canonical,
    ipa_to_phonemes,
    phoneme_to_oculus,
    viseme_to_phoneme,
)


def test_inventory_is_39_arpabet_plus_silence():
    assert len(ARPABET) == 39 and len(set(ARPABET)) == 39
    assert PHONEMES[0] == SILENCE and len(PHONEMES) == 40


@pytest.mark.parametrize(
    "symbol, expected",
    [("AA", "AA"), ("ah0", "AH"), ("IY1", "IY"), ("er2", "ER"), ("sp", "sil"), ("SIL", "sil"),
     ("<sil>", "sil"), ("", "sil"), ("pau", "sil"), (" zh ", "ZH")],
)
def test_canonical_strips_stress_and_maps_silence(symbol, expected):
    assert canonical(symbol) == expected


@pytest.mark.parametrize("symbol", ["QQ", "AX", "A1", "silent", "1"])
def test_unknown_symbol_is_a_clear_error(symbol):
    with pytest.raises(PhonemeError, match="unknown phoneme"):
        canonical(symbol)


@pytest.mark.parametrize(
    "ipa, expected",
    [
        ("tʃæt", ["CH", "AE", "T"]),
        ("t͡ʃ", ["CH"]),
        ("d͡ʒ", ["JH"]),
        ("ˈaɪ", ["AY"]),
        ("aʊ", ["AW"]),
        ("eɪ", ["EY"]),
        ("oʊ", ["OW"]),
        ("əʊ", ["OW"]),
        ("ɔɪ", ["OY"]),
        ("ɑː", ["AA"]),
        ("iː", ["IY"]),
        ("uː", ["UW"]),
        ("ɜː", ["ER"]),
        ("ɚ", ["ER"]),
        ("hɛˈləʊ", ["HH", "EH", "L", "OW"]),
        ("ðə", ["DH", "AH"]),
        ("θɪŋk", ["TH", "IH", "NG", "K"]),
        ("ʒ", ["ZH"]),
        ("ɪə", ["IH", "AH"]),
        ("ɡ", ["G"]),
        ("", []),
    ],
)
def test_ipa_espeak_and_cartesia_style(ipa, expected):
    assert ipa_to_phonemes(ipa) == expected


def test_ipa_unknown_character_is_named():
    with pytest.raises(PhonemeError, match="U\\+0444"):
        ipa_to_phonemes("ф")


def test_visemes_map_to_a_phoneme_of_their_group():
    assert viseme_to_phoneme("PP", "oculus") == "P"
    assert viseme_to_phoneme(1, "oculus") == "P"
    assert viseme_to_phoneme("viseme_aa", "oculus") == "AA"
    assert [viseme_to_phoneme(i, "azure") for i in (0, 2, 21)] == ["sil", "AA", "P"]
    assert viseme_to_phoneme("@", "polly") == "AH"
    assert viseme_to_phoneme("sil", "polly") == "sil"
    # every Oculus viseme round-trips through its representative phoneme
    for name in OCULUS_VISEMES:
        assert phoneme_to_oculus(viseme_to_phoneme(name, "oculus")) == name


@pytest.mark.parametrize("label, scheme", [(22, "azure"), ("x", "polly"), (15, "oculus"), ("PP", "sapi")])
def test_unknown_viseme_is_an_error(label, scheme):
    with pytest.raises(PhonemeError):
        viseme_to_phoneme(label, scheme)


def test_every_phoneme_has_an_oculus_viseme():
    assert {phoneme_to_oculus(p) for p in PHONEMES} == set(OCULUS_VISEMES)


def test_mapper_fallback_counts_and_logs_once(caplog):
    mapper = PhonemeMapper(on_unknown="fallback")
    with caplog.at_level("WARNING"):
        assert mapper.canonical("QQ") == "sil"
        assert mapper.canonical("QQ") == "sil"
        assert mapper.canonical("AA1") == "AA"
        assert mapper.viseme(99, "azure") == "sil"
    assert mapper.unknown == {"QQ": 2, "azure:99": 1}
    assert mapper.unknown_total == 3
    assert sum("QQ" in r.message for r in caplog.records) == 1


def test_mapper_raises_by_default():
    with pytest.raises(PhonemeError):
        PhonemeMapper().canonical("QQ")
