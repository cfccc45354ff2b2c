"""flowguard.eval.context: what a rollout depends on, fingerprinted by content."""

from __future__ import annotations

from dataclasses import replace

from flowguard.eval.context import RunContext


def test_fingerprint_follows_the_files_behind_the_import_strings_and_the_gate(tmp_path):
    pkg = tmp_path / "fakepkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("def track(ref):\n    return ref\n")
    (pkg / "weights.bin").write_bytes(b"\x00" * 16)
    gen = tmp_path / "genpkg"
    gen.mkdir()
    (gen / "__init__.py").write_text("def load(**kw):\n    return None\n")
    (gen / "model.pt").write_bytes(b"v1")
    (tmp_path / "cal.npz").write_bytes(b"calibration v1")
    (tmp_path / "gate.toml").write_text('[semantic]\ncalibration = "cal.npz"\n')
    ctx = RunContext(tracker="fakepkg:track", gate="gate.toml", encoder="minilm",
                     generators=(("genpkg:load", "{}"),), app_dir=str(tmp_path))
    fp = ctx.fingerprint()
    assert fp == ctx.fingerprint() and set(fp) == {"settings", "generator", "tracker", "gate"}
    (pkg / "README.md").write_text("notes")  # docs and result tables are not inputs
    (pkg / "results.csv").write_text("a,b\n1,2\n")
    assert ctx.fingerprint() == fp
    (pkg / "weights.bin").write_bytes(b"\x01" * 16)  # a new checkpoint next to the code
    fp2 = ctx.fingerprint()
    assert fp2["tracker"] != fp["tracker"] and fp2["gate"] == fp["gate"] and fp2["settings"] == fp["settings"]
    (gen / "model.pt").write_bytes(b"v2")  # a retrained generator
    fp3 = ctx.fingerprint()
    assert fp3["generator"] != fp2["generator"] and fp3["tracker"] == fp2["tracker"]
    (tmp_path / "cal.npz").write_bytes(b"calibration v2")  # a file the Gate TOML names
    fp4 = ctx.fingerprint()
    assert fp4["gate"] != fp3["gate"]
    (tmp_path / "gate.toml").write_text('# a comment\n[semantic]\ncalibration = "cal.npz"\n')
    assert ctx.fingerprint()["gate"] == fp4["gate"]  # comments are not settings
    (tmp_path / "gate.toml").write_text('[semantic]\ncalibration = "cal.npz"\n[instability]\ntau_stab = 0.1\n')
    assert ctx.fingerprint()["gate"] != fp4["gate"]
    assert replace(ctx, num_probes=8).fingerprint()["settings"] != fp["settings"]
    assert replace(ctx, e_dof_exclude=()).fingerprint()["settings"] != fp["settings"]
    moved = replace(ctx, gate=str(tmp_path / "gate.toml"))  # the same file by another path
    assert moved.fingerprint()["settings"] == ctx.fingerprint()["settings"]


def test_context_round_trips_through_its_worker_dict():
    ctx = RunContext(tracker="a:b", generators=(("m:f", '{"x": 1}'),), e_dof_exclude=("*wrist*",))
    assert RunContext.from_dict(ctx.to_dict()) == ctx
