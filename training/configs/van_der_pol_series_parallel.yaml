# Series-parallel training (sigma at the measured state), evaluated in free run.
dataset: {recipe: datasets/van_der_pol.yaml, dir: datasets/generated/van_der_pol}
model: {kind: dnn, A: -2.0, input_mode: direct, sigma: {name: sigmoid, a: 4.0, b: 1.0, c: 2.0}}
windows: {length: 20, stride: 10, batch_size: 32}
train: {mode: series-parallel, lr: 0.05, max_epochs: 20, patience: 5}
eval: {baselines: [linear]}
name: dnn_sp
out: runs/train-van_der_pol-sp
