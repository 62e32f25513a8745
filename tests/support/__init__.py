"""Helpers the tests (and the fuzz benchmark) share: the mutation library and its oracles, the fuzz
campaign, random model inputs. Never imported by the stipgraph package."""
