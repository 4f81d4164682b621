# Single-layer DNN x_hat' = A x_hat + W1 sigma(x_hat) + u on the Van der Pol dataset,
# free-run training on 20-sample windows (1 s), rk4 at the sampling period.
dataset: {recipe: datasets/van_der_pol.yaml, dir: datasets/generated/van_der_pol}
model:
  kind: dnn
  A: -2.0
  input_mode: direct
  sigma: {name: sigmoid, a: 4.0, b: 1.0, c: 2.0}
windows: {length: 20, stride: 10, batch_size: 32}
train: {mode: free-run, method: rk4, substeps: 1, adjoint: false, loss: mse, lr: 0.05,
        max_epochs: 20, patience: 5, gradient_clip_val: 1.0, seed: 0}
eval: {baselines: [linear, mlp], mlp: {max_epochs: 20}}
name: dnn
out: runs/train-van_der_pol
