"""What ``import torch_ballistic`` imports, and pytorch-kinematics as a whole package after it."""

from __future__ import annotations

import subprocess
import sys
import textwrap

HEAVY = ("matplotlib", "mujoco", "pytorch_kinematics.ik", "pytorch_kinematics.mjcf", "ray", "tensorboard")


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_the_package_and_an_arm_import_nothing_heavy_and_pytorch_kinematics_is_whole_when_asked():
    """The arm's kinematics take pytorch-kinematics' URDF parser and chain, not its __init__ (its IK
    imports matplotlib.pyplot, its MJCF reader mujoco); nothing imports matplotlib before a figure.
    Then ``import pytorch_kinematics`` gives the whole package at its first name, with the same
    classes the arm's chain has; imported first, it is left as it is."""
    got = _run(f"""
        import sys, torch
        import torch_ballistic as tb
        arm = tb.Arm.default()
        J = arm.jacobian(torch.tensor([0.1, 0.6, -1.2], dtype=torch.float64))
        assert J.shape == (3, 3) and arm._pk_chain.__class__.__name__ == "SerialChain"
        print(sorted(m for m in {HEAVY!r} if m in sys.modules))
        import pytorch_kinematics as pk
        assert "pytorch_kinematics.ik" not in sys.modules  # nothing asked yet
        assert isinstance(arm._pk_chain, pk.SerialChain)  # its __init__ runs here
        from pytorch_kinematics import build_serial_chain_from_urdf, PseudoInverseIK
        assert "pytorch_kinematics.ik" in sys.modules and pk.transforms.Transform3d is not None
        try:
            pk.no_such_name
        except AttributeError as exc:
            print("refused:", exc)
    """)
    assert got == "[]\nrefused: module 'pytorch_kinematics' has no attribute 'no_such_name'"
    first = _run("""
        import sys
        import pytorch_kinematics as pk
        import torch_ballistic as tb
        assert sys.modules["pytorch_kinematics"] is pk and tb._pk.install() is pk
        print(isinstance(tb.Arm.default()._pk_chain, pk.SerialChain))
    """)
    assert first == "True"
