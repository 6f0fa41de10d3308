import pytest

from flowpolicy.policy.cpu_units import bf16_emulated, cpu_units, first_processor, int8_dot_emulated

pytestmark = pytest.mark.unit

AMX = "processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_vnni avx512_bf16 amx_bf16 amx_tile amx_int8\n\n"
ICE_LAKE = "processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_vnni\n\nprocessor\t: 1\nflags\t\t: fpu avx2\n"
ZEN3 = "processor\t: 0\nflags\t\t: fpu avx2 fma\n"
ALDER_LAKE = "processor\t: 0\nflags\t\t: fpu avx2 fma avx_vnni\n"


@pytest.mark.parametrize("text, units, emulated", [
    (AMX, ["avx512_bf16", "amx_bf16", "avx512_vnni", "amx_int8"], False),
    (ICE_LAKE, ["avx512_vnni"], True),                 # the first processor's flags
    ("processor\t: 0\n", [], True),                  # no flags line: no units
])
def test_units_come_from_the_first_flags_line(tmp_path, text, units, emulated):
    (tmp_path / "cpuinfo").write_text(text)
    assert cpu_units(tmp_path / "cpuinfo") == units
    assert bf16_emulated(tmp_path / "cpuinfo") is emulated


@pytest.mark.parametrize("text, emulated", [(AMX, False), (ICE_LAKE, False), (ALDER_LAKE, False), (ZEN3, True)])
def test_int8_dot_products_are_emulated_without_vnni_or_amx(tmp_path, text, emulated):
    (tmp_path / "cpuinfo").write_text(text)
    assert int8_dot_emulated(tmp_path / "cpuinfo") is emulated


def test_unreadable_flags_are_unknown_not_emulated(tmp_path):
    assert cpu_units(tmp_path / "missing") is None
    assert bf16_emulated(tmp_path / "missing") is False
    assert int8_dot_emulated(tmp_path / "missing") is False


def test_the_first_processor_s_fields_are_read_up_to_the_first_blank_line(tmp_path):
    (tmp_path / "cpuinfo").write_text("processor\t: 0\ncpu family\t: 6\nmodel\t\t: 106\nmodel name\t: Xeon\n"
                                      "power management:\n\nprocessor\t: 1\nmodel\t\t: 143\n")
    assert first_processor(tmp_path / "cpuinfo") == {"processor": "0", "cpu family": "6", "model": "106",
                                                     "model name": "Xeon", "power management": ""}
    assert first_processor(tmp_path / "missing") is None
