"""The algorithm scripts end with one appendix, the run plumbing, and it is the same text in all of them: an edit
to it is made in every script. Each script reads on its own: none names another."""

import difflib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = ["fast_td3.py", "fast_sac.py", "ppo_baseline.py"]
BANNER = "# ===== Appendix: run plumbing"


def appendix(name: str) -> str:
    text = (REPO / name).read_text()
    assert text.count(BANNER) == 1, f"{name} should have one appendix banner ({BANNER} ...), has {text.count(BANNER)}"
    assert text.index("\ndef train(") < text.index(BANNER), f"{name}: the appendix comes after train()"
    return text[text.index(BANNER):]


@pytest.mark.parametrize("name", SCRIPTS[1:])
def test_every_script_ends_with_the_same_appendix(name):
    reference, ours = appendix(SCRIPTS[0]), appendix(name)
    if ours != reference:
        diff = difflib.unified_diff(reference.splitlines(keepends=True), ours.splitlines(keepends=True),
                                    f"{SCRIPTS[0]} (appendix)", f"{name} (appendix)", n=1)
        pytest.fail(f"the appendices have drifted apart; make the same edit in every script:\n{''.join(diff)}")


@pytest.mark.parametrize("name", SCRIPTS)
def test_no_script_names_another(name):
    text = (REPO / name).read_text()
    named = [other for other in SCRIPTS if other != name and other.removesuffix(".py") in text]
    assert not named, f"{name} names {named}: a script reads on its own (a checkpoint's tag names its writer)"
