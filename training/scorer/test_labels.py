"""Checks of the label mapping and the error helpers (run: PYTHONPATH=training python -m scorer.test_labels)."""

import numpy as np

from .data import label_from_errors, rotation_error_deg, translation_error_deg


def test_label_mapping():
    # Mean of R and t errors: 0° → 1, 10° → 0.5, 20° → 0, beyond → 0 (negative), never below 0.
    assert label_from_errors(0.0, 0.0) == 1.0
    assert abs(label_from_errors(5.0, 15.0) - 0.5) < 1e-12
    assert label_from_errors(20.0, 20.0) == 0.0
    assert label_from_errors(90.0, 0.0) == 0.0
    assert abs(label_from_errors(2.0, 0.0) - 0.95) < 1e-12
    lab = label_from_errors(np.linspace(0, 40, 81), np.zeros(81))
    assert np.all(np.diff(lab) <= 0), "labels fall monotonically with the error"


def test_errors():
    c, s = np.cos(np.radians(10)), np.sin(np.radians(10))
    r = np.array([[[c, 0, s], [0, 1, 0], [-s, 0, c]]])
    assert abs(rotation_error_deg(r, np.eye(3))[0] - 10.0) < 1e-9
    assert abs(translation_error_deg(np.array([[0, 0, 1.0]]), np.array([0, 1.0, 0]))[0] - 90) < 1e-9
    assert translation_error_deg(np.zeros((1, 3)), np.array([0, 0, 1.0]))[0] == 90.0


if __name__ == "__main__":
    test_label_mapping()
    test_errors()
    print("ok")
