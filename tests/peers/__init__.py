"""Peers written from robcal's documents only: they share no code with robcal or its mocks."""
