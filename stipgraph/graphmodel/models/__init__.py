"""The networks and fitted estimators of stage two; `graphmodel.registry` names them."""
