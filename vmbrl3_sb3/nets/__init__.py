"""Network building blocks: encoders (ConvMAE, MAE, CNN), the RSSM, MLP heads."""
