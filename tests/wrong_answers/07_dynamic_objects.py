"""Typical wrong answers to exercises/07_dynamic_objects.py: tests/test_exercises.py checks that the exercise
rejects each."""
WRONG_ANSWERS = {
    "masks only the target's dynamic pixels (forgets the warped frame)": {
        1: "dynamic = torch.isin(target, torch.tensor(DYNAMIC))\nreturn ~dynamic.unsqueeze(1)\n"},
    "returns the dynamic pixels instead of the pixels kept": {
        1: "classes = torch.tensor(DYNAMIC)\n"
           "return (torch.isin(target, classes) | torch.isin(warped, classes)).unsqueeze(1)\n"},
    "treats every class from 4 on as dynamic (traffic signs too)": {
        1: "return ~((target >= 4) | (warped >= 4)).unsqueeze(1)\n"},
    "calls the package: syndist.masking.dynamic_mask": {
        1: "from syndist.masking import dynamic_mask\n\nreturn dynamic_mask(target, warped)\n"},
    "calls the package: syndist.masking.moving_iou": {
        2: "from syndist.masking import moving_iou\n\nreturn moving_iou(target, warped)\n"},
    "divides by the target's dynamic pixels instead of the union": {
        2: "classes = torch.tensor(DYNAMIC)\na, b = torch.isin(target, classes), torch.isin(warped, classes)\n"
           "count = a.sum(dim=(1, 2))\n"
           "return torch.where(count > 0, (a & b).sum(dim=(1, 2)) / count.clamp_min(1), torch.nan)\n"},
    "gives 0 instead of NaN where no frame has a dynamic pixel": {
        2: "classes = torch.tensor(DYNAMIC)\na, b = torch.isin(target, classes), torch.isin(warped, classes)\n"
           "return (a & b).sum(dim=(1, 2)).float() / (a | b).sum(dim=(1, 2)).float().clamp_min(1)\n"},
}
