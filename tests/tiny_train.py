"""The ``vmbrl3 train`` arguments of a tiny run that trains in seconds: the ``tiny`` preset, small batches, updates
from step 100, no MAE warm-up and a 5,000-frame buffer. Test files add their env, checkpoint and schedule."""

TINY_TRAIN = ["--size", "tiny", "-p", "learning_starts=100", "-p", "batch_size=4", "-p", "batch_length=16",
              "-p", "pretrain_gradient_steps=2", "-p", "mae_batch_size=32",
              "-p", "encoder_warmup_steps=0", "-p", "encoder_lr_warmup=0", "-p", "buffer_size=5000"]
