"""jaxgrasp.scorer_training: labelled grasp sets and training of the learned grasp scorers.

labels       ground-truth labels against the full mesh: GPD's antipodal rule, PointNetGPD's classes
grasp_set    labelled grasp sets: views, candidates, labels and the scorers' inputs, cached as .npz
train        training of PointNetGPD and of GPD's dense layers on class-balanced batches
report       held-out evaluation, the W_u check, weights + metrics.json + model_card.md
"""
