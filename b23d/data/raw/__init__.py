"""Readers for the raw RGB-D layouts that ``b23d prepare`` turns into registration pairs."""
