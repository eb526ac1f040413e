"""Every stage end to end (the demo): the top floor of the library, above the rooms it strings together
(synth, tiles, pairing, learn, evaluate, localize)."""
