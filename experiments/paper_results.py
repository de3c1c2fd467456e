"""The paper's simulation success rates (%), per task and method, to set beside ours.

From the PPI paper's RLBench2 tables: full PPI as the mean of 3 checkpoints x 100
rollouts (its main table, with the spread over checkpoints) and, for the
ablation variants, their best checkpoint (its ablation table, where full PPI's
best checkpoint is 98 / 91 / 84 / 47 / 100 / 93 / 65, mean 82.6).
"""

from __future__ import annotations

# Task order of the paper's tables, with the short names its columns use.
TASKS = (
    ("push_box", "box"),
    ("lift_ball", "ball"),
    ("put_item_in_drawer", "drawer"),
    ("pick_laptop", "laptop"),
    ("sweep_to_dustpan", "dustpan"),
    ("lift_tray", "tray"),
    ("handover_item_easy", "handover"),
)

# Full PPI, mean over 3 checkpoints (main table).
PPI_MEAN = dict(push_box=96.7, lift_ball=89.3, put_item_in_drawer=79.7, pick_laptop=46.3,
                sweep_to_dustpan=98.7, lift_tray=92.0, handover_item_easy=62.7)  # fmt: skip

# Best checkpoint per method (ablation table); "ppi" is full PPI.
BEST_CHECKPOINT = {
    "continuous": dict(push_box=84, lift_ball=24, put_item_in_drawer=41, pick_laptop=0,
                       sweep_to_dustpan=98, lift_tray=82, handover_item_easy=4),
    "keyframe": dict(push_box=84, lift_ball=94, put_item_in_drawer=36, pick_laptop=0,
                     sweep_to_dustpan=92, lift_tray=12, handover_item_easy=25),
    "continuous_on_keypose": dict(push_box=71, lift_ball=81, put_item_in_drawer=29,
                                  pick_laptop=1, sweep_to_dustpan=99, lift_tray=86,
                                  handover_item_easy=8),
    "continuous_on_pointflow": dict(push_box=92, lift_ball=77, put_item_in_drawer=84,
                                    pick_laptop=29, sweep_to_dustpan=99, lift_tray=89,
                                    handover_item_easy=50),
    "ppi": dict(push_box=98, lift_ball=91, put_item_in_drawer=84, pick_laptop=47,
                sweep_to_dustpan=100, lift_tray=93, handover_item_easy=65),
}  # fmt: skip

# The 7-task means the paper prints.
MEANS = {"ppi_3ckpt": 80.8, "continuous": 47.6, "keyframe": 49.0,
         "continuous_on_keypose": 53.6, "continuous_on_pointflow": 74.3, "ppi": 82.6}  # fmt: skip


def paper_value(task: str, variant: str) -> float | None:
    """The paper's number for (task, variant): 3-checkpoint mean for ppi, best otherwise."""
    if variant == "ppi":
        return PPI_MEAN.get(task)
    return BEST_CHECKPOINT.get(variant, {}).get(task)
