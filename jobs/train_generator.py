"""Ray job: train the diffusion model generator on queries joined with stage-2 omega*.

    python jobs/train_generator.py --preset local --out runs/NAME
    ray job submit --working-dir . -- python jobs/train_generator.py --preset paper --out URI

Rerunning the same command resumes: committed shards are skipped, a finished job does no work.
"""

import sys
from pathlib import Path

# Under `ray job submit --working-dir .` the submitted checkout must win over an installed copy.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from qgmg.pipeline import job_main  # noqa: E402

if __name__ == "__main__":
    sys.exit(job_main(["train_generator"], prog="train_generator"))
