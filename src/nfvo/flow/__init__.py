"""Normal flow: NFlowNet, the classical baseline, ground truth from depth + pose, training."""
