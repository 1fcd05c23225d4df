"""Flag help of the Atari command lines: one short line per flag, about the project, not its
history."""

import inspect
import re

import pytest

import meirl_atari as ma
from test_meirl_atari import atari_expert, av, load_script

probe = load_script("probe_latent_disc", "studies/atari/latent_discriminator")
random_play = load_script("atari_random")
frame_information = load_script("atari_frame_information", "studies/atari/frame_information")
world_model_fit = load_script("atari_world_model_fit", "studies/atari/frame_information")


@pytest.mark.parametrize("module", [ma, av, atari_expert, probe, random_play, frame_information,
                                    world_model_fit],
                         ids=lambda m: m.__name__)
def test_every_flag_has_one_short_line_of_help_without_history(module):
    classes = [c for c in reversed(module.Args.__mro__) if "__dataclass_fields__" in vars(c)]
    # the engine's Args extends the learner's
    source = "".join(inspect.getsource(c) for c in classes)
    fields = [f.name for f in module.Args.__dataclass_fields__.values()]
    helps = re.findall(r'^    (\w+): [^\n]*\n    """(.*?)"""', source, flags=re.M | re.S)
    assert [name for name, _ in helps] == fields  # every field documented right below it
    for name, text in helps:
        assert "\n" not in text and len(text) <= 110, (name, text)
        assert not re.search(r"\b(session|issue|follow-up)\b", text, flags=re.I), (name, text)
    assert not re.search(r"\b(session \d|issue \d)", module.__doc__ or "", flags=re.I)
