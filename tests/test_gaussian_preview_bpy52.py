"""Preview Through Camera in the current Blender LTS as an artist has it: the clean bpy 5.2 module
environment (.venv-bpy52: Python 3.13 and only bpy, made by scripts/setup_env.sh), where Pillow,
torch, OpenCV and OpenEXR do not exist. The add-on renders through a camera whose rotation holds
entries like -4.4e-08 with the job Python .venv/bin/python; the preview Image must equal the
pipeline's own render of that view, and a failing job's message must reach the operator's error
and the Gaussians panel."""
from __future__ import annotations

import json
import time

import pytest

from addon_helpers import GAUSSIAN_PREVIEW_BODY, ROOT, check_gaussian_preview, gaussian_preview_case, run_addon_script

pytestmark = pytest.mark.slow  # end to end: left out of `scripts/test.sh --quick`

BPY52_PYTHON = ROOT / ".venv-bpy52" / "bin" / "python"


@pytest.mark.slow
def test_preview_through_camera_in_clean_bpy52(tmp_path, monkeypatch):
    if not BPY52_PYTHON.is_file():
        pytest.fail(f"{BPY52_PYTHON}: no clean bpy 5.2 environment; run `bash scripts/setup_env.sh` "
                    "(it needs a Python 3.13: $POI_PYTHON313, python3.13, or pyenv's 3.13)")
    for name in ("PYTHONPATH", "POI_PYTHON", "VIRTUAL_ENV"):  # nothing of the job environment leaks in
        monkeypatch.delenv(name, raising=False)
    case = gaussian_preview_case(tmp_path)
    start = time.monotonic()
    result = run_addon_script(GAUSSIAN_PREVIEW_BODY, tmp_path, args=[json.dumps(case)], python=str(BPY52_PYTHON),
                              timeout=900)
    assert result["bpy_version"][:2] == [5, 2], result["bpy_version"]
    value = check_gaussian_preview(case, result)
    print(f"bpy {result['bpy_version']}: preview PSNR {value:.1f} dB against the pipeline's render "
          f"({time.monotonic() - start:.0f} s)")
    assert "Traceback" not in result["_stderr"], result["_stderr"][-3000:]
