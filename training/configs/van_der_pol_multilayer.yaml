# DNN with hidden width k: x_hat' = A x_hat + W1 sigma(V1 x_hat) + u, W1 (2, 320), V1 (320, 2)
# (1280 parameters, the MLP baseline's 1282), W1 and V1 trained by free-run backprop.
# Each model has its own optimiser: train.* for the DNN, eval.mlp.* for the MLP baseline.
# Scale out with train.accelerator (auto: a GPU when present), devices, strategy
# (e.g. ddp, ddp_spawn), num_nodes; train.precision: 64 or 32.
dataset: {recipe: datasets/van_der_pol.yaml, dir: datasets/generated/van_der_pol}
model:
  kind: multilayer
  k: 320
  A: -2.0
  input_mode: direct
  sigma: {name: sigmoid, a: 4.0, b: 1.0, c: 2.0}
windows: {length: 20, stride: 10, batch_size: 32}
train: {mode: free-run, lr: 0.01, max_epochs: 45, patience: 10, seed: 0,
        accelerator: auto, devices: 1, strategy: auto, num_nodes: 1, precision: 64,
        loggers: [tensorboard, csv], callbacks: []}
eval:
  baselines: [linear, mlp]
  mlp: {lr: 0.01, max_epochs: 45, patience: 10, hidden: 32, depth: 2}
name: dnn
out: runs/train-van_der_pol-multilayer
