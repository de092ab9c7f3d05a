"""Tests of the dataset readers and the BOP writer."""
