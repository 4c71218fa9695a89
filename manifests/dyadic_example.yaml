# Example manifest for any dyadic corpus (`vapdata scan dyadic --root DIR --manifest THIS`).
# Paths are relative to --root (default: this file's folder). Speaker A first.
corpus: dyadic
sessions:
  - id: call_0001
    language: en
    speakers:
      - role: caller
        audio: call_0001/caller.wav
        video: call_0001/caller.mp4
        transcript: call_0001/caller.transcript.csv   # start;end;text;conf
      - role: callee
        audio: call_0001/callee.wav
        va: call_0001/vad_callee.txt                  # <name> <start> <end> [speech]
