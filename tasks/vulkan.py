"""Make sure ManiSkill3 (SAPIEN) finds a Vulkan device, even on a CPU-only machine.

SAPIEN needs Vulkan even for state observations. On a machine without a GPU, Mesa's
software rasteriser lavapipe works (Mesa >= 23). We select it only when the user has not
configured a Vulkan driver and no NVIDIA GPU is present, and we never override a choice.
"""

from __future__ import annotations

import glob
import os
import shutil

from tasks.errors import BenchError

ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d")
INSTALL_HINT = (
    "install Mesa's lavapipe: `apt-get install mesa-vulkan-drivers libvulkan1` "
    "(Debian 12: add `-t bookworm-backports`; scripts/install.sh does this)"
)


def has_nvidia_gpu() -> bool:
    return os.path.exists("/proc/driver/nvidia/version") or shutil.which("nvidia-smi") is not None


def find_lavapipe_icd() -> str | None:
    for directory in ICD_DIRS:
        found = sorted(glob.glob(os.path.join(directory, "lvp_icd*.json")))
        if found:
            return found[0]
    return None


def ensure_vulkan() -> None:
    """Select lavapipe if needed; raise a one-line BenchError if no Vulkan driver exists."""
    if os.environ.get("VK_ICD_FILENAMES") or os.environ.get("VK_DRIVER_FILES"):
        return
    if has_nvidia_gpu():
        return
    icd = find_lavapipe_icd()
    if icd is None:
        raise BenchError(f"ManiSkill3 needs a Vulkan driver and none was found; {INSTALL_HINT}")
    os.environ["VK_ICD_FILENAMES"] = icd


def explain_vulkan_failure(error: Exception) -> BenchError | None:
    """Turn SAPIEN's low-level render-device errors into one actionable line."""
    text = str(error)
    markers = ("rendering device", "physical device", "vk::", "Vulkan", "ErrorIncompatibleDriver")
    if any(m in text for m in markers):
        return BenchError(f"no usable Vulkan device for ManiSkill3 ({text.strip()}); {INSTALL_HINT}")
    return None
