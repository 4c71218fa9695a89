"""Media decoding: audio (:mod:`vapdata.media.audio`) and video (``vapdata.media.video``)."""
