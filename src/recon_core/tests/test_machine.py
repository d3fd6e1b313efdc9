"""The machine line of model cards and benchmark records."""

from recon_core.machine import cpu_model, describe_machine


def test_the_cpu_model_comes_from_cpuinfo(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9B14\n"
                       "flags\t\t: fpu avx512_bf16\n")
    assert cpu_model(cpuinfo) == "AMD EPYC 9B14"
    assert cpu_model(tmp_path / "missing") != ""
    assert "cores" in describe_machine()
