"""The CPU line every figure carries: family, model and AMD generation from /proc/cpuinfo."""
from diffusion_policy.accel import isa

ZEN1 = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 23
model\t\t: 1
model name\t: AMD EPYC
flags\t\t: fpu avx2 f16c

processor\t: 1
vendor_id\t: AuthenticAMD
cpu family\t: 25
model\t\t: 17
"""

SPR = """processor\t: 0
vendor_id\t: GenuineIntel
cpu family\t: 6
model\t\t: 143
model name\t: Intel(R) Xeon(R) Platinum 8481C
"""


def test_parse_reads_the_first_processor_only():
    assert isa.parse_cpu_id(ZEN1) == ("AuthenticAMD", 23, 1)
    assert isa.parse_cpu_id(SPR) == ("GenuineIntel", 6, 143)
    assert isa.parse_cpu_id("") == ("", None, None)
    assert isa.parse_cpu_id("model name\t: Virtual CPU\nmodel\t: x\n") == ("", None, None)


def test_amd_generations():
    assert isa.amd_generation(23, 1) == "Zen 1"      # EPYC 7001 (Naples)
    assert isa.amd_generation(23, 49) == "Zen 2"     # EPYC 7002 (Rome)
    assert isa.amd_generation(25, 1) == "Zen 3"      # EPYC 7003 (Milan)
    assert isa.amd_generation(25, 17) == "Zen 4"     # EPYC 9004 (Genoa)
    assert isa.amd_generation(25, 160) == "Zen 4"    # EPYC 97x4 (Bergamo)
    assert isa.amd_generation(26, 2) == "Zen 5"
    assert isa.amd_generation(21, 1) == ""
    assert isa.amd_generation(None, 1) == ""


def test_summary_names_the_generation_where_known(monkeypatch):
    monkeypatch.setattr(isa, "cpu_id", lambda: ("AuthenticAMD", 23, 1))
    monkeypatch.setattr(isa, "cpu_model", lambda: "AMD EPYC")
    monkeypatch.setattr(isa, "cpu_flags", lambda: frozenset({"avx2"}))
    line = isa.cpu_summary()
    assert line.startswith("AMD EPYC (family 23 model 1, Zen 1; AVX2; no AVX-512, no AMX; torch")
    monkeypatch.setattr(isa, "cpu_id", lambda: ("GenuineIntel", 6, 143))
    monkeypatch.setattr(isa, "cpu_flags", lambda: frozenset({"avx2", "avx512f", "amx_tile"}))
    assert "(family 6 model 143; AVX2, AVX-512, AMX; torch" in isa.cpu_summary()
    monkeypatch.setattr(isa, "cpu_id", lambda: ("", None, None))
    assert "(AVX2, AVX-512, AMX; torch" in isa.cpu_summary()
