<?xml version="1.0" encoding="UTF-8"?>
<!-- One lane; the limit only scales SUMO's speed factors (v0 = speedFactor x limit). -->
<edges>
    <edge id="road" from="start" to="end" numLanes="1" speed="40.0" priority="1"/>
</edges>
