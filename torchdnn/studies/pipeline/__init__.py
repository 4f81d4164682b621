"""The end-to-end pipeline: generate data, train an identifier, adapt it on line and track."""
