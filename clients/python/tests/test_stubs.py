"""The committed stubs are what proto/ generates (run scripts/generate_stubs.py after a change)."""
import filecmp
import importlib.util
import pathlib

HERE = pathlib.Path(__file__).resolve().parent


def test_committed_stubs_match_the_protos(tmp_path):
    spec = importlib.util.spec_from_file_location("generate_stubs", HERE.parent / "scripts" / "generate_stubs.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    gen.generate(tmp_path)
    committed = HERE.parent / "warden_client" / "_pb"
    fresh = sorted(p.name for p in tmp_path.iterdir())
    assert fresh == sorted(p.name for p in committed.iterdir() if p.name != "__pycache__")
    stale = [name for name in fresh if not filecmp.cmp(tmp_path / name, committed / name, shallow=False)]
    assert not stale, f"stale stubs {stale}: run clients/python/scripts/generate_stubs.py"
