"""The set-up leaves the headless OpenCV in place (sapien's dependency installs the GUI one)."""

import importlib.metadata

import cv2
import pytest


def test_opencv_is_the_headless_build() -> None:
    gui = [line.split(":", 1)[1].strip() for line in cv2.getBuildInformation().splitlines()
           if line.strip().startswith("GUI:")]
    assert gui == ["NONE"]
    with pytest.raises(importlib.metadata.PackageNotFoundError):
        importlib.metadata.version("opencv-python")
