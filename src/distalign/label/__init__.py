"""Human preference labels for policy-labeled preference learning (chapter 5).

``distalign label queries`` renders segment pairs with their policy labels and oracle scores
(:mod:`~distalign.label.queries`); ``serve`` shows them to annotators in a browser
(:mod:`~distalign.label.server`, answers in :mod:`~distalign.label.store`); ``export`` writes
the answers as an ordinary preference dataset (:mod:`~distalign.label.export`) that every
preference method reads. :mod:`~distalign.label.client` holds the scripted teacher as an HTTP
client and the online learner's label source. See docs/labelling.md.
"""
