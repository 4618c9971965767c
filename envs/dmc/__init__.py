"""DeepMind Control Suite tasks ported to MJX from dm_control's own models and task code."""
