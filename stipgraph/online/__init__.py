"""Online crossing prediction next to a tracker: a run folder and per-frame boxes in, K-frame forecasts out.

    from stipgraph import OnlinePredictor, Pedestrian

    predictor = OnlinePredictor.load("runs/paper_h30", width=1920, height=1080)
    for frame, boxes in enumerate(tracker):          # boxes: {track id: (x1, y1, x2, y2)}
        forecasts = predictor.update(frame, [Pedestrian(i, box) for i, box in boxes.items()])
        for track_id, forecast in forecasts.items():
            print(track_id, forecast.probabilities[-1], forecast.complete)
"""

from stipgraph.online.inputs import FrameObject, Pedestrian, Prediction
from stipgraph.online.predictor import OnlinePredictor

__all__ = ["FrameObject", "OnlinePredictor", "Pedestrian", "Prediction"]
