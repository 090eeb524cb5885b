"""The README's first-screen Python example runs as written on a freshly built release."""
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _first_python_block() -> str:
    m = re.search(r"```python\n(.*?)```", README.read_text(), re.S)
    assert m, "README.md has no python example"
    return m.group(1)


def test_readme_example_runs(release_dir, world_root, capsys):
    code = _first_python_block()
    assert "demo/release" in code and "demo/world" in code
    code = code.replace('"demo/release"', repr(str(release_dir))).replace('"demo/world"', repr(str(world_root)))
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    ds, batch = namespace["ds"], namespace["batch"]
    assert len(ds) > 0 and set(ds["box"]) <= {1, 2, 3}
    assert tuple(batch["image1"].shape[1:]) == (3, 180, 320)
    assert str(batch["cam2_from_cam1"].dtype) == "torch.float64"


def test_readme_names_the_two_setup_commands():
    text = README.read_text()
    assert "make demo" in text and "make test" in text
