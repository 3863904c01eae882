"""The paper's keypoint vocabulary without a simulator: the attention-file format."""
