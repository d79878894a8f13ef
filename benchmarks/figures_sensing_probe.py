"""Why the uplink sensing error (Fig. 6) behaves as it does: echo-to-residual-interference ratio
after the sensing combiner W_S, per Nr, for the two gamma_ul readings (NOTES 7, 16).

For one geometry (the Table I initial positions, seed S) and a state-error magnitude |e| (m), it
prints, per Nr: the echo power through W_S, the UAV interference power through W_S, and their ratio
in dB.  MUSIC finds the object only where this ratio is well above 0 dB.

    .venv/bin/python benchmarks/figures_sensing_probe.py [--uavs 50] [--seed 1] [--error 10]
"""
from __future__ import annotations

import argparse

import numpy as np

from isac_ota.config import Scenario
from isac_ota.controller import BSController, uplink_gamma
from isac_ota.math import uplink as ul
from isac_ota.math.channels import draw_channels
from isac_ota.reference import initial_state, make_reference


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--uavs", type=int, default=50)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--error", type=float, nargs="*", default=[30.0, 1.0, 0.01],
                   help="rms state-error levels (m) to evaluate (the swarm converges over a run)")
    p.add_argument("--antennas", type=int, nargs="*", default=[10, 20, 30, 40, 50, 55, 60])
    p.add_argument("--sensing-dim", type=int, default=0, help="uplink.sensing_dim (0 = auto: Nr - N, at least 2)")
    a = p.parse_args()
    print(f"N={a.uavs}, seed={a.seed}; ratio = echo / residual UAV interference after W_S, per slot (dB)")
    print("echo/noise = echo power through W_S over d sigma^2 (dB)")
    print(f"{'Nr':>4} {'d':>3} {'gamma mode':>10} {'gamma_ul':>10} {'echo/noise':>10} "
          + " ".join(f"{'|e|=' + format(e, 'g'):>10}" for e in a.error))
    for nr in a.antennas:
        for mode in ("paper", "power"):
            s = Scenario().with_overrides({"swarm.uavs": a.uavs, "bs.antennas_rx": nr, "bs.antennas_tx": nr,
                                           "seed": a.seed, "uplink.gamma_mode": mode,
                                           "uplink.sensing_dim": min(a.sensing_dim, nr)})
            x = initial_state(s)
            ref = make_reference(s, 1)
            gamma = uplink_gamma(s, x - ref.x[0])
            ch = draw_channels(s, x[:, :3], 0)
            H = gamma * ch.H_ul
            d = ul.sensing_dim(nr, a.uavs, s.uplink.sensing_dim)
            W_S = ul.sensing_matrix(H, d)
            bs = BSController(s, a.uavs)
            echo = W_S @ (ch.G @ bs.radar_uplink_tx(0))           # (d, 6)
            p_echo = np.mean(np.sum(np.abs(echo) ** 2, axis=0))
            rng = np.random.default_rng(0)
            cells = []
            for e in a.error:
                y = e * rng.standard_normal((a.uavs, 6))
                interf = W_S @ (H @ y)
                p_int = np.mean(np.sum(np.abs(interf) ** 2, axis=0))
                cells.append(f"{10 * np.log10(p_echo / p_int):10.1f}")
            snr = 10 * np.log10(p_echo / (d * s.sigma2))
            print(f"{nr:4d} {d:3d} {mode:>10} {gamma:10.3g} {snr:10.1f} " + " ".join(cells))


if __name__ == "__main__":
    main()
