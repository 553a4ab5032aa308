"""The PrefMMT paper's Table 1, as data: mean and std over 5 runs per (task, method).

IQL on rewards learned from 100 human queries.  D4RL rows: normalised score; MetaWorld rows:
success rate (%).  "IQL" is IQL with the task reward (the oracle).  The domain averages are the
paper's own rows (each mean equals the mean of its four task means, to rounding).
"""
from __future__ import annotations

METHODS = ("IQL", "MR", "PrefLSTM", "PT", "CPL", "PrefIntra", "PrefInter", "PrefMMT")

# task (our generated name) -> method -> (mean, std)
_ROWS = {
    "walker2d-medium-expert": ((103.31, 1.18), (99.77, 2.31), (93.96, 6.90), (103.52, 0.45),
                               (93.70, 0.49), (102.56, 1.43), (104.97, 1.24), (113.00, 0.57)),
    "walker2d-medium-replay": ((73.03, 0.79), (71.47, 3.81), (63.02, 6.27), (75.48, 1.53),
                               (43.67, 3.76), (60.81, 13.60), (65.96, 8.58), (75.35, 0.21)),
    "hopper-medium-expert": ((69.20, 3.23), (76.91, 1.04), (59.41, 7.75), (83.77, 3.01),
                             (66.42, 0.98), (68.53, 6.58), (78.65, 1.30), (80.27, 6.21)),
    "hopper-medium-replay": ((58.25, 17.35), (29.73, 3.98), (51.12, 8.23), (69.24, 0.15),
                             (83.63, 9.97), (53.45, 14.86), (64.18, 17.27), (84.40, 2.45)),
    "antmaze-large-play": ((35.55, 1.75), (8.10, 1.10), (6.71, 4.66), (18.20, 1.60),
                           (15.39, 2.65), (16.75, 0.75), (18.45, 7.25), (41.03, 1.41)),
    "antmaze-large-diverse": ((32.20, 2.10), (1.66, 0.65), (0.00, 0.00), (16.65, 3.65),
                              (10.27, 1.86), (11.55, 3.15), (11.10, 0.20), (38.58, 5.19)),
    "antmaze-medium-play": ((67.35, 1.25), (48.75, 3.95), (15.41, 5.21), (67.05, 1.45),
                            (45.18, 3.57), (61.55, 0.55), (62.00, 1.40), (66.21, 2.45)),
    "antmaze-medium-diverse": ((60.00, 1.90), (10.70, 0.20), (15.55, 5.55), (62.40, 2.80),
                               (41.63, 3.41), (61.40, 0.70), (59.95, 2.35), (79.85, 0.94)),
    "sweep-into": ((43.52, 0.67), (46.68, 1.22), (45.65, 0.35), (44.70, 1.20),
                   (22.75, 2.62), (45.35, 1.40), (43.98, 1.58), (58.17, 1.41)),
    "drawer-open": ((66.43, 0.98), (64.71, 1.59), (64.90, 0.95), (65.55, 0.70),
                    (34.91, 3.84), (65.45, 1.95), (66.22, 1.12), (81.21, 3.56)),
    "button-press": ((67.82, 0.42), (66.38, 0.88), (68.80, 0.15), (67.65, 1.65),
                     (44.76, 3.61), (68.60, 1.65), (67.30, 1.85), (78.64, 1.41)),
    "window-close": ((72.42, 0.53), (75.40, 1.15), (70.42, 1.77), (71.47, 2.12),
                     (48.13, 5.37), (70.74, 1.16), (71.22, 1.28), (74.40, 2.05)),
}

_AVERAGES = {
    "gym": ((75.95, 5.64), (69.47, 2.79), (66.88, 7.29), (83.00, 1.29),
            (71.86, 3.80), (71.34, 9.12), (78.44, 7.10), (88.26, 2.36)),
    "antmaze": ((48.78, 1.75), (17.30, 1.48), (9.42, 3.86), (41.08, 2.38),
                (28.12, 2.87), (37.81, 1.29), (37.88, 2.80), (56.42, 2.50)),
    "metaworld": ((62.55, 0.65), (63.29, 1.21), (62.44, 0.81), (62.34, 1.42),
                  (37.64, 3.86), (62.54, 1.54), (62.18, 1.46), (73.11, 2.11)),
}

PAPER_TABLE1: dict[str, dict[str, tuple[float, float]]] = {
    task: dict(zip(METHODS, cells)) for task, cells in _ROWS.items()}
PAPER_AVERAGES: dict[str, dict[str, tuple[float, float]]] = {
    domain: dict(zip(METHODS, cells)) for domain, cells in _AVERAGES.items()}


def paper_cell(task: str, method: str) -> tuple[float, float] | None:
    """(mean, std) reported in the paper, or None when the paper has no such cell."""
    return PAPER_TABLE1.get(task, {}).get(method)


def paper_average(domain: str, method: str) -> tuple[float, float] | None:
    return PAPER_AVERAGES.get(domain, {}).get(method)
