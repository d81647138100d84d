"""System identification of the stage from recorded runs: linear and gray-box fits."""
