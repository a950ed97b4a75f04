"""Scripted pick-and-place of one block, watched in Meshcat.

    python examples/pick_place.py [--seed 0] [--record out/pick_place.html]

The diagram is the station (FR3 + gripper + camera) plus the arm's control
stack (differential-IK trajectory source -> joint impedance controller); the
block is held by friction only. Copy this file to script your own motions.
"""

import argparse

from pydrake.geometry import StartMeshcat

from novaplan_drake.demos.pick_place import run_pick_place, seeded_plan
from novaplan_drake.scenario import load_scenario


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--record", help="save a Meshcat replay (HTML)")
    args = parser.parse_args()

    scenario = load_scenario(filename="scenarios.yaml",
                             scenario_name="PickPlace")
    meshcat = StartMeshcat()
    # The seed draws where the block starts and where it should go.
    plan = seeded_plan(args.seed)
    result = run_pick_place(scenario, plan, meshcat, realtime_rate=1.0)
    print(result)
    if args.record:
        with open(args.record, "w", encoding="utf-8") as f:
            f.write(meshcat.StaticHtml())
    input("Press Enter to exit (the replay stays in Meshcat until then).")


if __name__ == "__main__":
    main()
