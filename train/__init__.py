"""train: StackFLOW from data to results, in rooms by stage: data → model → fit → eval → report → demo."""
