"""Grasping (§5): GG-CNN (`ggcnn`), the RF-steered grasp planner (`planner`), crops and grasp
labels rendered from scenes (`labels`) and its trainer (`train`)."""
